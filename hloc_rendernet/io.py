"""hloc's file formats: features / global / matches HDF5, pairs, results, intrinsics.

Every reader raises an error that names the file and what is wrong with it. Every HDF5
writer writes a group under a temporary name and moves it into place only when complete,
so an interrupted run never leaves a half-written group behind.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from .geometry import pose_matrix, qvec_to_rotmat, rotmat_to_qvec

PARTIAL_GROUP = "__partial__"
# The name prefix of every virtual view in features, global-features, pairs and results files (hloc keys by name).
VIRTUAL_PREFIX = "virtual/"


class FormatError(ValueError):
    """An input file exists but does not have the expected content."""


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's key of a pair in matches.h5."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy pair key (still read by hloc)."""
    return names_to_pair(name0, name1, separator="_")


def require_file(path: Path, what: str) -> Path:
    """path, or FileNotFoundError naming what is missing (or not a file) and where."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path}")
    if not path.is_file():
        raise FileNotFoundError(f"{what} is not a file: {path}")
    return path


def open_h5(path: Path, mode: str = "r", what: str = "HDF5 file") -> h5py.File:
    """Open an HDF5 file, turning h5py's opaque errors into ones that name the file."""
    path = Path(path)
    if mode == "r":
        require_file(path, what)
    try:
        return h5py.File(str(path), mode, libver="latest")
    except OSError as e:
        if "unable to lock file" in str(e):  # HDF5's file lock: the file is fine, another process holds it
            # a reader blocks writers and a writer blocks readers: opened to read, the other one is writing
            doing = "writing it" if mode == "r" else "reading or writing it"
            raise OSError(f"{what} {path} is open in another process ({doing}); run one job per output folder at "
                          f"a time: {e}") from e
        raise FormatError(f"{what} {path} is not a readable HDF5 file (truncated or corrupt?): {e}") from e


def list_h5_names(path: Path) -> list[str]:
    """Names of all groups that hold datasets (hloc's list_h5_names), partial groups excluded."""
    names = set()
    with open_h5(path) as fd:
        def visit(_, obj):
            if isinstance(obj, h5py.Dataset):
                parent = obj.parent.name.strip("/")
                if not parent.startswith(PARTIAL_GROUP):
                    names.add(parent)
        fd.visititems(visit)
    return sorted(names)


def write_group(fd: h5py.File, name: str, data: dict[str, np.ndarray], attrs: dict | None = None,
                dataset_attrs: dict[str, dict] | None = None):
    """Write datasets under group ``name`` atomically (replacing an existing group).

    attrs: attributes of the group; dataset_attrs: {dataset key: its attributes}.
    """
    tmp = f"{PARTIAL_GROUP}/{uuid.uuid4().hex}"
    grp = fd.create_group(tmp)
    try:
        for key, value in data.items():
            grp.create_dataset(key, data=value)
        for key, value in (attrs or {}).items():
            grp.attrs[key] = value
        for key, key_attrs in (dataset_attrs or {}).items():
            for attr, value in key_attrs.items():
                grp[key].attrs[attr] = value
    except BaseException:
        del fd[tmp]
        raise
    else:
        if name in fd:
            del fd[name]
        fd.move(tmp, name)
    finally:
        if len(fd[PARTIAL_GROUP]) == 0:
            del fd[PARTIAL_GROUP]


def clean_partial(fd: h5py.File):
    """Drop groups left by an interrupted write."""
    if PARTIAL_GROUP in fd:
        del fd[PARTIAL_GROUP]


def _get_dataset(fd: h5py.File, path: Path, name: str, key: str) -> np.ndarray:
    if name not in fd:
        raise KeyError(f"{name!r} is not in {path}")
    grp = fd[name]
    if key not in grp:
        raise FormatError(f"{path}: group {name!r} has no dataset {key!r} (has {sorted(grp.keys())})")
    return grp[key][()]


def read_features(path: Path, name: str, keys=("keypoints", "descriptors", "scores", "image_size")) -> dict:
    """Local features of one image from an hloc features.h5."""
    with open_h5(path, what="features file") as fd:
        return {k: _get_dataset(fd, path, name, k) for k in keys if k != "scores" or "scores" in fd.get(name, {})}


def read_keypoints(path: Path, name: str) -> np.ndarray:
    """Keypoints (N, 2) of one image, hloc convention."""
    with open_h5(path, what="features file") as fd:
        kp = _get_dataset(fd, path, name, "keypoints")
    if kp.ndim != 2 or kp.shape[1] != 2:
        raise FormatError(f"{path}: keypoints of {name!r} have shape {kp.shape}, expected (N, 2)")
    return kp


def read_global(path: Path, names: list[str]) -> np.ndarray:
    """Global descriptors (len(names), D) from an hloc global-feats.h5."""
    with open_h5(path, what="global features file") as fd:
        desc = [_get_dataset(fd, path, n, "global_descriptor") for n in names]
    return np.stack(desc, 0) if desc else np.zeros((0, 0), np.float32)


def find_pair(fd: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Key of a pair in an open matches file and whether it is stored reversed (hloc's rules)."""
    pair = names_to_pair(name0, name1)
    if pair in fd:
        return pair, False
    pair = names_to_pair(name1, name0)
    if pair in fd:
        return pair, True
    for old in (names_to_pair_old(name0, name1), names_to_pair_old(name1, name0)):
        if old in fd:
            return old, old != names_to_pair_old(name0, name1)
    raise KeyError(f"pair ({name0}, {name1}) is not in matches file {fd.filename}")


def read_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Matched index pairs (M, 2) and their scores (M) of (name0, name1)."""
    with open_h5(path, what="matches file") as fd:
        pair, reverse = find_pair(fd, name0, name1)
        matches = fd[pair]["matches0"][()]
        scores = fd[pair]["matching_scores0"][()] if "matching_scores0" in fd[pair] else np.ones(len(matches))
    idx = np.where(matches != -1)[0]
    m = np.stack([idx, matches[idx]], -1)
    if reverse:
        m = np.flip(m, -1).copy()
    return m, scores[idx]


def text_lines(path: Path, what: str) -> Iterator[tuple[int, str, list[str]]]:
    """(1-based line number, stripped line, its whitespace-separated fields) of each line of a text file, blank
    lines and ``#`` comments skipped; FileNotFoundError naming ``what`` where the file is missing."""
    path = require_file(path, what)
    for i, line in enumerate(path.read_text().splitlines()):
        line = line.strip()
        if line and not line.startswith("#"):
            yield i + 1, line, line.split()


def parse_pairs(path: Path) -> list[tuple[str, str]]:
    """Pairs from a text file, one ``name0 name1`` per line."""
    pairs = []
    for n, line, parts in text_lines(path, "pairs file"):
        if len(parts) != 2:
            raise FormatError(f"{path}:{n}: expected 'name0 name1', got {line!r}")
        pairs.append((parts[0], parts[1]))
    return pairs


def parse_retrieval(path: Path) -> dict[str, list[str]]:
    """Pairs file as {query: [db names in file order]}."""
    retrieval: dict[str, list[str]] = {}
    for q, r in parse_pairs(path):
        retrieval.setdefault(q, []).append(r)
    return retrieval


def write_pairs(path: Path, pairs: list[tuple[str, str]]):
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("".join(f"{a} {b}\n" for a, b in pairs))


def write_poses(path: Path, poses: dict[str, np.ndarray]):
    """Results file: ``name qw qx qy qz tx ty tz`` of each cam_from_world (4 x 4)."""
    lines = []
    for name, T in poses.items():
        q = rotmat_to_qvec(T[:3, :3])
        t = T[:3, 3]
        lines.append(" ".join([name] + [f"{x:.10g}" for x in (*q, *t)]))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("\n".join(lines) + ("\n" if lines else ""))


def read_poses(path: Path) -> dict[str, np.ndarray]:
    """Results or ground-truth file -> {name: cam_from_world 4 x 4}; a name given twice is a FormatError."""
    poses, lines = {}, {}
    for n, line, parts in text_lines(path, "poses file"):
        if len(parts) != 8:
            raise FormatError(f"{path}:{n}: expected 'name qw qx qy qz tx ty tz', got {len(parts)} fields")
        if parts[0] in lines:  # two poses of one query contradict each other: never let the last one win
            raise FormatError(f"{path}:{n}: {parts[0]} already has a pose on line {lines[parts[0]]}; "
                              "a poses file holds one line per image")
        try:
            vals = np.array(parts[1:], dtype=np.float64)
        except ValueError as e:
            raise FormatError(f"{path}:{n}: non-numeric pose: {line!r}") from e
        q = vals[:4]
        if not np.isfinite(vals).all() or np.linalg.norm(q) < 1e-8:
            raise FormatError(f"{path}:{n}: invalid quaternion or translation: {line!r}")
        poses[parts[0]] = pose_matrix(qvec_to_rotmat(q / np.linalg.norm(q)), vals[4:])
        lines[parts[0]] = n
    return poses


def read_intrinsics(path: Path) -> dict[str, dict]:
    """hloc's ``queries_with_intrinsics.txt``: ``name MODEL w h params...`` -> {name: camera}.

    The model must be one of COLMAP's, with its number of parameters (:func:`check_camera_line`).
    """
    cameras, lines = {}, {}
    for n, line, parts in text_lines(path, "intrinsics file"):
        if len(parts) < 5:
            raise FormatError(f"{path}:{n}: expected 'name MODEL width height params...', got {line!r}")
        if parts[0] in lines:
            raise FormatError(f"{path}:{n}: {parts[0]} already has a camera on line {lines[parts[0]]}")
        cameras[parts[0]] = check_camera_line(parts[1:], f"{path}:{n}")
        lines[parts[0]] = n
    return cameras


def write_intrinsics(path: Path, cameras: dict[str, dict]):
    lines = [" ".join([name, c["model"], str(c["width"]), str(c["height"])] + [f"{p:.10g}" for p in c["params"]])
             for name, c in cameras.items()]
    Path(path).write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------
# Input checks shared by the readers


_CAMERA_MODEL_PARAMS: dict[str, tuple[str, ...] | None] = {}


def camera_model_params(model: str) -> tuple[str, ...] | None:
    """Names of the parameters of a COLMAP camera model (pycolmap's own table), None for an unknown model."""
    if model not in _CAMERA_MODEL_PARAMS:
        import pycolmap  # lazy: most readers never need it
        names = None
        if model != "INVALID" and model in pycolmap.CameraModelId.__members__:
            camera = pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1)
            names = tuple(p.strip() for p in camera.params_info.split(","))
        _CAMERA_MODEL_PARAMS[model] = names
    return _CAMERA_MODEL_PARAMS[model]


def check_camera_line(fields: list[str], where: str) -> dict:
    """``MODEL WIDTH HEIGHT PARAMS...`` -> camera dict, or FormatError at ``where`` (file:line).

    A model COLMAP does not know, or the wrong number of parameters for it, is refused here: pycolmap would
    raise an error naming no file, or a camera one parameter short would shift cx into cy unseen.
    """
    model = fields[0] if fields else ""
    names = camera_model_params(model)
    if names is None:
        import pycolmap
        known = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
        raise FormatError(f"{where}: unknown camera model {model!r} (COLMAP's models: {', '.join(known)})")
    try:
        width, height = int(fields[1]), int(fields[2])
        params = [float(x) for x in fields[3:]]
    except (IndexError, ValueError) as e:
        raise FormatError(f"{where}: non-numeric size or parameters: {' '.join(fields)!r}") from e
    if len(params) != len(names):
        raise FormatError(f"{where}: camera model {model} takes {len(names)} parameters ({', '.join(names)}), "
                          f"got {len(params)}: {' '.join(fields[3:])!r}")
    if width <= 0 or height <= 0:
        raise FormatError(f"{where}: camera size must be positive, got {width} x {height}")
    if not np.isfinite(params).all():
        raise FormatError(f"{where}: camera parameters must be finite, got {' '.join(fields[3:])!r}")
    if names[0] in ("f", "fx") and params[0] <= 0:
        raise FormatError(f"{where}: the focal length must be positive, got {params[0]:g}")
    return {"model": model, "width": width, "height": height, "params": params}


def _torch_load_reason(e: BaseException) -> str:
    """What torch says is wrong with a file, without its advice (never to load with weights_only=False)."""
    import re
    text = str(e)
    if "WeightsUnpickler error:" in text:  # the reason sits after torch's long preamble
        text = text.split("WeightsUnpickler error:", 1)[1]
    for advice in ("Please use `torch.serialization", "Please file an issue", "Check the documentation"):
        text = text.split(advice, 1)[0]
    sentences = re.split(r"(?<=\.)\s+", " ".join(text.split()))
    text = " ".join(s for s in sentences if "weights_only" not in s).strip().rstrip(".")
    if not text and isinstance(e, EOFError):
        text = "the file ends early (empty or truncated)"
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def load_torch_file(path: Path, what: str, map_location="cpu"):
    """``torch.load(path, weights_only=True)``; an unreadable file raises FormatError naming it and what torch
    found, without torch's advice to load it unsafely (only tensors and plain Python values are read)."""
    import torch
    try:
        return torch.load(str(path), map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - pickle / zip / EOF errors of many types
        # from None: the chained torch error would print that advice under ours
        raise FormatError(f"{path}: not a readable {what} ({_torch_load_reason(e)})") from None


# ------------------------------------------------------------------------------------------- crash-safe writes

H5_PARTIAL_SUFFIX = ".partial"
# seconds between checkpoints of an atomic_h5 write (0: after every group; the kill test uses it)
H5_CHECKPOINT_S = float(os.environ.get("HLOC_RENDERNET_H5_CHECKPOINT_S", "60"))


class atomic_h5:  # noqa: N801 - a context manager, used as a function
    """Write an HDF5 file so that a SIGKILL at any moment leaves ``path`` absent or a complete, closed file.

        with atomic_h5(path, record) as out:
            for ...:
                write_group(out.fd, name, data)
                out.tick()          # checkpoint when H5_CHECKPOINT_S have passed

    Writes go to ``<path>.partial`` (a copy of ``path``, or a new file); :meth:`checkpoint` closes it,
    ``os.replace``-s it onto ``path`` (atomic) and reopens a fresh copy; the exit does the same once more. ``path``
    itself is never open for writing, so HDF5's "file is already open for write" status flag (superblock v3,
    ``libver='latest'``) can never be left set on it by a kill: at worst the partial is, and a stale
    ``<path>.partial`` (the suffix is reserved for this writer; checked not to be open in a live process) is
    removed on start. Groups stay atomic inside the file (:func:`write_group`), so a checkpoint holds only
    complete groups. On a Python exception the partial is closed and committed too (its groups are complete), so an
    interrupted run resumes from where it stopped; if it cannot be closed cleanly it is dropped and ``path`` keeps
    its last checkpoint.

    record: the provenance record set as the root attribute (so the partial is recognisably ours).
    Cost: one copy of the file at start and at each checkpoint (never when nothing is written: callers open it
    only with work to do), and twice its size on disk meanwhile. For an InLoc-scale features.h5 (a few GB,
    ~1-3 s per GB to copy on an SSD) checkpoints every 60 s keep the copies to a few percent of the run.
    A kill loses at most the groups written since the last checkpoint. Not covered: power loss (no fsync).
    """

    def __init__(self, path: Path, record: dict | None = None, what: str = "HDF5 file",
                 interval_s: float | None = None):
        self.path, self.record, self.what = Path(path), record, what
        self.partial = self.path.with_name(self.path.name + H5_PARTIAL_SUFFIX)
        self.interval_s = H5_CHECKPOINT_S if interval_s is None else interval_s
        self.fd = None

    def _remove_stale(self):
        if not self.partial.exists():
            return
        try:  # a live writer holds HDF5's lock on it
            h5py.File(str(self.partial), "r").close()
        except OSError as e:
            if "unable to lock file" in str(e):
                raise OSError(f"{self.what} {self.path} is being written by another process ({self.partial} is "
                              "locked); run one job per output folder at a time") from e
        self.partial.unlink()  # left by a killed run: path holds its last checkpoint

    def _open(self):
        if self.path.exists():
            shutil.copyfile(self.path, self.partial)
        # the default (earliest) format: a killed writer of an earliest-format file leaves no status flag set
        self.fd = h5py.File(str(self.partial), "a")
        clean_partial(self.fd)
        if self.record is not None:
            from .provenance import write_record
            write_record(self.path, self.record, fd=self.fd)
        self.fd.flush()
        self._last = time.monotonic()

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._remove_stale()
        self._open()
        return self

    def _commit(self):
        self.fd.close()
        self.fd = None
        os.replace(self.partial, self.path)

    def checkpoint(self):
        """Make what is written so far ``path``'s content, then continue on a fresh copy."""
        self._commit()
        self._open()

    def tick(self):
        """Checkpoint if the interval has passed since the last one."""
        if time.monotonic() - self._last >= self.interval_s:
            self.checkpoint()

    def __exit__(self, exc_type, exc, tb):
        if self.fd is None:
            return False
        try:
            self._commit()
        except BaseException:
            if self.partial.exists():
                self.partial.unlink()
            if exc_type is None:
                raise
        return False
