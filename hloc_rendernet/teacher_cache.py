"""The teacher cache: each training frame's teacher outputs on disk, computed once and then only loaded.

A frame's record (:meth:`hloc_rendernet.train_data.FrameSet.record`) is built from a few arrays: the resized
image (H, W, 3) uint8, its world XYZ (H, W, 3) float32 and the local teacher's outputs on that image,
``keypoints`` (N, 2), ``scores`` (N,), ``descriptors`` (n, N) and the dense map ``dense`` (n, h, w); the global
teacher's descriptor (m,) follows from them and the global model. The cache stores exactly these arrays, as the
teacher returned them (uncompressed), and the records are built from them by one code path whether they were
loaded or computed, so a run with the cache trains bit-identically to one without. What a training step costs
then is RenderNet's forward and backward, the render of its pair, and the loading (docs/cost.md, "Training steps:
the teacher cache").

Layout. A cache is a folder of HDF5 *shards* ``part-*.h5``. New frames are kept in memory and written as a new
shard every :data:`FLUSH_S` seconds or :data:`FLUSH_BYTES` bytes and when the stage ends
(:meth:`TeacherCache.close`); a shard is written with :class:`hloc_rendernet.io.atomic_h5` (under a
``.partial`` name, moved into place complete) and never modified after, so a kill leaves complete shards and at
worst a stale ``.partial`` (removed at the next open), and two processes filling one cache never overwrite each
other's frames. In a shard, one group per frame, named by the view's name (``scene0000_00/color/000010.jpg``, a
cutout's name), holds the six arrays (:data:`FRAME_KEYS`), written with :func:`hloc_rendernet.io.write_group`,
with attributes ``image_sha256`` (of the image file's bytes), ``camera`` and ``cam_from_world`` of the view;
``__global__/<model id>/<frame name>`` holds the ``global_descriptor`` of one global model
(:func:`global_model_id`: a hash of its kind, conf, fitted_on tag and arrays), so that a descriptor is only ever
read for the model that made it.

Record. Each shard carries the provenance record (:func:`record`, the root attribute) of what makes its values: the
local teacher's conf as the model merged it, the sha256 of its weights (the state dict's tensors), the frames'
image_size, the device type the teacher runs on (cpu or cuda) and the dataset root. A cache with a shard of another
record is refused (:class:`hloc_rendernet.provenance.ProvenanceError`: the shard, the first difference, what to
do), never used or replaced silently; ``overwrite`` replaces it. The torch thread count and the torch / kornia
versions are stored beside the record (attribute :data:`ENV_ATTR`) and only compared to warn: XFeat's outputs move
by float rounding between thread counts, which the training run's own record leaves free as well
(:data:`hloc_rendernet.train.RESUME_FREE`), so such a cache holds the other setting's outputs.

Checks on read. A frame group is used only if it has the six arrays with the shapes a record needs and its
attributes match the view (the image file's bytes, camera, pose); otherwise it is recomputed, with a warning, and
written again (a later shard supersedes an earlier one). A shard that cannot be read raises a FormatError naming it
when the cache is opened, before any training step; a read that fails later recomputes the frame. A shard that
cannot be written (disk full, ...) gives a warning and the run goes on with its frames in memory only.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import uuid
from pathlib import Path
from typing import Optional

import h5py
import numpy as np
import torch

from . import io, logger, provenance

STEP = "teacher_cache"
FORMAT = 1
SHARD_GLOB = "part-*.h5"
GLOBAL_GROUP = "__global__"
FRAME_KEYS = ("image", "xyz", "keypoints", "scores", "descriptors", "dense")
ENV_ATTR = "hloc_rendernet_environment"
FLUSH_S = 60.0              # seconds between shards while frames are computed (a kill loses at most these)
FLUSH_BYTES = 256 * 2**20   # ... or this many bytes of new frames kept in memory


def weights_identity(model: torch.nn.Module) -> str:
    """``sha256:`` of a model's state dict (names, dtypes, shapes and bytes of its tensors, sorted by name)."""
    h = hashlib.sha256()
    for key, value in sorted(model.state_dict().items()):
        t = value.detach().cpu().contiguous()
        h.update(f"{key}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + h.hexdigest()


def global_model_id(model) -> str:
    """The id (32 hex digits) of a fitted :class:`~hloc_rendernet.teachers.global_descriptors.GlobalModel`: a
    hash of its kind, conf, fitted_on tag and arrays."""
    h = hashlib.sha256(provenance.canonical({"kind": model.kind, "conf": model.conf,
                                             "fitted_on": model.fitted_on}).encode())
    for name in ("mean", "projection", "eigenvalues", "codebook"):
        a = getattr(model, name)
        h.update(f";{name}:".encode())
        if a is not None:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype}:{a.shape}:".encode() + a.tobytes())
    return h.hexdigest()[:32]


def record(teacher, image_size, device, dataset_root) -> dict:
    """The provenance record of a cache of ``teacher``'s outputs (a BaseModel: its merged ``conf`` and weights) on
    frames resized to ``image_size`` (W, H), run on ``device``, of the dataset under ``dataset_root``."""
    conf = {"teacher": dict(teacher.conf), "image_size": [int(image_size[0]), int(image_size[1])],
            "device": torch.device(device).type, "format": FORMAT}
    inputs = {"teacher_weights": weights_identity(teacher), "dataset": provenance.root_identity(Path(dataset_root))}
    return provenance.make_record(STEP, conf, inputs)


def record_key(record: dict) -> str:
    """12 hex digits of the sha256 of a cache record's conf and inputs (what two records are compared on)."""
    return provenance.sha256_of({"conf": record["conf"], "inputs": record["inputs"]})[:12]


def environment(device) -> dict:
    """What may move the teacher's outputs by float rounding without changing the record (compared to warn)."""
    import kornia
    device = torch.device(device)
    return {"torch": torch.__version__, "kornia": kornia.__version__, "threads": torch.get_num_threads(),
            "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"}


def view_check(view, image_size) -> dict:
    """What a cached frame of ``view`` must match: the frames' size (W, H), the image file's sha256, the view's
    camera (canonical JSON) and cam_from_world (4, 4) float64."""
    return {"image_size": (int(image_size[0]), int(image_size[1])),
            "image_sha256": provenance.content_sha256(Path(view.image_path)),
            "camera": provenance.canonical(view.camera),
            "cam_from_world": np.asarray(view.cam_from_world, np.float64)}


def frame_problem(grp: h5py.Group, check: dict) -> Optional[str]:
    """Why a frame group cannot be used for the view of ``check`` (:func:`view_check`), or None."""
    missing = [k for k in FRAME_KEYS if k not in grp or not isinstance(grp[k], h5py.Dataset)]
    if missing:
        return f"has no {missing}"
    s = {k: grp[k].shape for k in FRAME_KEYS}
    W, H = check["image_size"]
    N = s["keypoints"][0] if s["keypoints"] else -1  # the keypoints' count and the maps' channels
    n = s["dense"][0] if s["dense"] else -1
    expected = {"image": (H, W, 3), "xyz": (H, W, 3), "keypoints": (N, 2), "scores": (N,), "descriptors": (n, N)}
    wrong = [f"{k} {s[k]} (expected {e})" for k, e in expected.items() if s[k] != e]
    if len(s["dense"]) != 3:
        wrong.append(f"dense {s['dense']} (expected (n, h, w))")
    if grp["image"].dtype != np.uint8:
        wrong.append(f"image of dtype {grp['image'].dtype} (expected uint8)")
    if wrong:
        return "has " + ", ".join(wrong)
    attrs = grp.attrs
    if attrs.get("image_sha256") != check["image_sha256"]:
        return "was computed from another image file (its sha256 differs)"
    if attrs.get("camera") != check["camera"]:
        return "was computed with another camera"
    pose = attrs.get("cam_from_world")
    if pose is None or not np.array_equal(np.asarray(pose), check["cam_from_world"]):
        return "was computed with another pose"
    return None


def _remove_stale_partials(folder: Path):
    """Drop ``*.partial`` shards left by a killed writer (a live writer's is locked by HDF5: kept)."""
    for partial in folder.glob(SHARD_GLOB + io.H5_PARTIAL_SUFFIX):
        try:
            h5py.File(str(partial), "r").close()
        except OSError as e:
            if "unable to lock file" in str(e):
                continue  # another process is writing it
        partial.unlink(missing_ok=True)


class TeacherCache:
    """The teacher cache in ``folder`` for frames of ``record`` (:func:`record`); see the module docstring.

    :meth:`get` / :meth:`put` a frame's arrays (dict of :data:`FRAME_KEYS`) by its name, :meth:`get_global` /
    :meth:`put_global` a global descriptor by (model id, name), :meth:`close` at the end (writes what is new).
    Opening refuses shards of another record (ProvenanceError; ``overwrite``: they are deleted) and unreadable
    shards (FormatError).
    """

    def __init__(self, folder: Path, record: dict, device="cpu", overwrite: bool = False):
        self.folder, self.record = Path(folder), record
        self.env = environment(device)
        self._shards: dict[Path, h5py.File] = {}
        self._frames: dict[str, Path] = {}             # frame name -> shard holding it (the latest)
        self._globals: dict[tuple[str, str], Path] = {}  # (model id, frame name) -> shard
        self._pending: dict[str, tuple[dict, dict]] = {}  # group name -> (arrays, attrs), not written yet
        self._pending_bytes = 0
        self._last_flush = time.monotonic()
        self._failed = False
        self.loaded = self.computed = 0
        self._open(overwrite)

    # -- opening -------------------------------------------------------------------------------

    def _shard_record(self, path: Path) -> dict:
        try:
            old, state = provenance.read_state(path)
        except io.FormatError as e:
            raise io.FormatError(f"teacher cache shard {path} cannot be read ({e}); delete it (the frames it holds "
                                 "are computed again) or the whole folder") from e
        if old is None or state != "ok" or old.get("step") != STEP:
            raise provenance.ProvenanceError(
                f"{path} in the teacher cache {self.folder} is not a teacher cache shard of hloc_rendernet (no "
                f"{STEP} provenance record): it is never used or deleted; move it out of {self.folder}")
        return old

    def _open(self, overwrite: bool):
        if not self.folder.is_dir():
            return
        _remove_stale_partials(self.folder)
        shards = sorted(self.folder.glob(SHARD_GLOB))  # by name: in the order they were written
        olds = [self._shard_record(p) for p in shards]
        for path, old in zip(shards, olds):
            if provenance.same(old, self.record):
                continue
            diff = provenance.first_difference({"conf": old.get("conf"), "inputs": old.get("inputs")},
                                               {"conf": self.record["conf"], "inputs": self.record["inputs"]})
            if not overwrite:
                raise provenance.ProvenanceError(
                    f"teacher cache shard {path} was made for other frames or another teacher ({diff}): it is never "
                    f"used or replaced silently; delete {self.folder} (it is a cache: it is filled again), set "
                    "cache.dir to another folder, or pass --overwrite (overwrite=True) to replace it")
            logger.warning("Teacher cache %s was made for other frames or another teacher (%s): replacing it.",
                           self.folder, diff)
            for p in shards:
                p.unlink()
            return
        for path in shards:
            self._index(path)
        self._warn_environment(shards)

    def _index(self, path: Path):
        try:
            fd = h5py.File(str(path), "r")
            names = []
            fd.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
        except (OSError, RuntimeError, ValueError) as e:
            raise io.FormatError(f"teacher cache shard {path} cannot be read ({type(e).__name__}: {e}); delete it "
                                 "(the frames it holds are computed again) or the whole folder") from e
        self._shards[path] = fd
        for name in names:
            group, _, key = name.rpartition("/")
            if group.startswith(GLOBAL_GROUP + "/") and key == "global_descriptor":
                gid, _, frame = group[len(GLOBAL_GROUP) + 1:].partition("/")
                self._globals[gid, frame] = path
            elif key == "image" and not group.startswith((GLOBAL_GROUP, io.PARTIAL_GROUP)):
                self._frames[group] = path

    def _warn_environment(self, shards: list[Path]):
        for path in shards:
            raw = self._shards[path].attrs.get(ENV_ATTR)
            env = json.loads(raw) if raw is not None else None
            if env != self.env:
                diff = provenance.first_difference(env, self.env)
                logger.warning("Teacher cache %s holds frames computed with another setting (%s, shard %s): its "
                               "teacher outputs may differ from this setting's by float rounding; delete it for a "
                               "cache of this setting.", self.folder, diff, path.name)
                return

    # -- frames --------------------------------------------------------------------------------

    def get(self, name: str, check: dict) -> Optional[dict]:
        """The cached arrays of frame ``name`` if it is cached and matches ``check`` (:func:`view_check`), else
        None (a cached frame that does not match is dropped, with a warning, to be computed again)."""
        if name in self._pending:
            return self._pending[name][0]
        path = self._frames.get(name)
        if path is None:
            return None
        try:
            grp = self._shards[path][name]
            problem = frame_problem(grp, check)
            arrays = None if problem else {k: grp[k][()] for k in FRAME_KEYS}
        except (OSError, RuntimeError, ValueError, KeyError) as e:  # h5py's read errors
            problem = f"cannot be read ({type(e).__name__}: {e})"
        if problem:
            logger.warning("Teacher cache %s: frame %s %s: computing it again.", path, name, problem)
            del self._frames[name]
            return None
        self.loaded += 1
        return arrays

    def put(self, name: str, arrays: dict, check: dict):
        """Add frame ``name``'s arrays (written with the next shard) with the attributes of ``check``."""
        attrs = {"image_sha256": check["image_sha256"], "camera": check["camera"],
                 "cam_from_world": check["cam_from_world"]}
        self.computed += 1
        self._add(name, {k: arrays[k] for k in FRAME_KEYS}, attrs)

    def get_global(self, gid: str, name: str, dim: int) -> Optional[np.ndarray]:
        """The cached global descriptor (dim,) of frame ``name`` by the model ``gid``, or None."""
        key = f"{GLOBAL_GROUP}/{gid}/{name}"
        if key in self._pending:
            return self._pending[key][0]["global_descriptor"]
        path = self._globals.get((gid, name))
        if path is None:
            return None
        try:
            d = self._shards[path][key]["global_descriptor"]
            problem = None if d.shape == (dim,) else f"has shape {d.shape}, expected {(dim,)}"
            desc = None if problem else d[()]
        except (OSError, RuntimeError, ValueError, KeyError) as e:
            problem = f"cannot be read ({type(e).__name__}: {e})"
        if problem:
            logger.warning("Teacher cache %s: the global descriptor of %s %s: computing it again.", path, name, problem)
            del self._globals[gid, name]
            return None
        return desc

    def put_global(self, gid: str, name: str, desc: np.ndarray, model):
        """Add the global descriptor (m,) of frame ``name`` by ``model`` (its id ``gid``: :func:`global_model_id`;
        its kind and fitted_on tag go to the group's attributes)."""
        self._add(f"{GLOBAL_GROUP}/{gid}/{name}", {"global_descriptor": desc},
                  {"kind": model.kind, "fitted_on": model.fitted_on})

    def _add(self, key: str, arrays: dict, attrs: dict):
        if self._failed:
            return
        self._pending[key] = (arrays, attrs)
        self._pending_bytes += sum(np.asarray(a).nbytes for a in arrays.values())
        if self._pending_bytes >= FLUSH_BYTES or time.monotonic() - self._last_flush >= FLUSH_S:
            self.flush()

    # -- writing -------------------------------------------------------------------------------

    def flush(self):
        """Write the frames and descriptors added since the last flush as a new shard."""
        self._last_flush = time.monotonic()
        if not self._pending or self._failed:
            return
        path = self.folder / f"part-{time.time_ns():020d}-{os.getpid()}-{uuid.uuid4().hex[:8]}.h5"
        try:
            with io.atomic_h5(path, self.record, what="teacher cache shard", interval_s=float("inf")) as out:
                out.fd.attrs[ENV_ATTR] = json.dumps(self.env, sort_keys=True)
                for key, (arrays, attrs) in self._pending.items():
                    io.write_group(out.fd, key, arrays, attrs)
            self._index(path)
        except (OSError, RuntimeError, ValueError) as e:
            logger.warning("Could not write the teacher cache %s (%s: %s): this run keeps its frames in memory only.",
                           path, type(e).__name__, e)
            self._failed = True
        self._pending.clear()
        self._pending_bytes = 0

    def close(self):
        """Write what is new, then close the shards."""
        self.flush()
        for fd in self._shards.values():
            fd.close()
        self._shards.clear()
        self._frames.clear()
        self._globals.clear()
