"""Virtual database: RenderNet features of virtual views, written into the real database's hloc files.

    python -m hloc_rendernet.build_virtual_db --dataset DIR --features feats.h5 \\
        --global_features global-feats.h5 --checkpoint ckpt.pt --outputs OUT \\
        [--mode rendernet|projected|render_image] [--poses FILE] [--overwrite]

For every valid virtual view (:func:`virtual_views.sample_poses` + :func:`virtual_views.filter_valid`, or
the views of a poses file): choose nearby real database views as sources (:mod:`virtual_sources`:
:func:`render.select_sources`, re-ranked by centre distance + ``angle_weight * (1 - cos)`` of the optical axes),
render I_p, F_p and the projected keypoints (:func:`render.render`), run RenderNet_G / RenderNet_L, and write

- ``features.h5`` (the real database's file, in place): group ``virtual/...`` with ``keypoints`` (the
  projected keypoints, hloc's pixel convention), ``descriptors`` (D, N) (RenderNet_L's dense map sampled at
  them with the teacher's sampler), ``scores`` (the source keypoints' scores), ``image_size`` (w, h) and,
  only where the real groups have one, ``dense_descriptors``. **Every dataset takes the dtype of the same
  dataset in a real group of that file** (float16 / int64 for hloc's ``as_half``) and ``keypoints`` gets the
  real group's ``uncertainty`` attribute. Group attributes (outside hloc's schema, ignored by hloc):
  ``rendernet_mode``, ``local_teacher``, ``global_teacher``, ``checkpoint``, ``global_source``.
- ``global-feats.h5`` (in place): ``virtual/...`` with ``global_descriptor`` (D,) in the real groups' dtype.
  **Global space.** The descriptor must live where the real ones live (the fitted global model's PCA-whitened,
  L2-normalised space): RenderNet_G's raw output goes through the real database's fitted :class:`GlobalModel`,
  its whitened output must come from a checkpoint trained against the same fitted model (:mod:`compat`). The
  fitted model is the ``<global-feats stem>-model.npz`` that ``extract_global`` saves beside the file
  (``global_model`` to override).
- ``OUT/virtual-geometry.h5``: per virtual name, ``points3d`` (N, 3) float32 world point of each keypoint,
  ``camera`` (params, float64; attrs ``model``, ``width``, ``height``), ``cam_from_world`` (4, 4) float64,
  ``sources`` (names of the source views, utf-8 strings), ``source_index`` (N,) int32 index into
  ``sources`` of each keypoint's source view, ``source_keypoint`` (N,) int32 index of it in that view's
  group of features.h5; attrs ``mode``, ``floor``, ``scan``.
- ``OUT/virtual-db-report.json``: views sampled / valid / written / skipped, seconds per view.

Modes (the ablations)
    ``rendernet`` (default): local descriptors from RenderNet_L (``local_descriptors``: by default the
        keypoint correction, the source's descriptor plus RenderNet_L's change of F_p at the keypoint, read
        only where F_p exists), global from RenderNet_G, or with ``global_descriptor: teacher`` the fitted
        global model applied to the view's revised features (VLAD of RenderNet_L's keypoint descriptors, GeM of
        its map).
    ``projected``: the local descriptors are those projected from the sources without revision (the paper's
        "w/o local": ``render()['descriptors']``, exactly); the global descriptor is still RenderNet_G's (the
        paper removes only the local revision), or with ``global_descriptor: teacher`` the fitted global model
        applied to the projected features (VLAD of the projected descriptors, GeM of the valid cells of F_p),
        which needs no checkpoint.
    ``render_image`` (RenderImageNet): a network with RenderNet's input (I_p, F_p and their masks) synthesises
        the image (:class:`render_image_net.RenderImageNet`; the checkpoint given is one of it, saved with
        :func:`rendernet.save_checkpoint` and ``model_conf['architecture'] == 'render_image'``), then the local
        teacher runs on the synthesised image: descriptors are its dense map sampled at the projected keypoints
        (the 3D of the keypoints must stay known), the global descriptor is the fitted global model on the
        teacher's output (sparse descriptors for VLAD, the dense map for GeM).

Sources and descriptors: :mod:`virtual_sources` (shared with :mod:`pose_refinement`).

Teacher check
    A checkpoint whose teachers or dimensions disagree with the database's files raises ValueError naming the
    checkpoint and the file (:func:`compat.check_teachers`). Existing virtual groups written with another mode
    or teacher are an error too (use another file or ``overwrite``).

Streaming and resuming
    One view at a time (select, render, describe, write, release); only the SourceView cache is kept. A view
    counts as done only when features.h5, global-feats.h5 and virtual-geometry.h5 all have its group (each
    written atomically with :func:`io.write_group`); done views are skipped unless ``overwrite``.

:func:`rendernet.network_inputs` builds RenderNet's input from a render (the image resized to the teacher's
network size), as training does.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from pathlib import Path
from typing import Optional

import h5py
import numpy as np
import torch
from tqdm import tqdm

from . import filenames, logger, provenance
from . import virtual_views as vv
from .compat import cast_like, check_teachers, global_target, local_teacher_of, match_global_space, reference_group
from .conf import merge_conf
from .datasets.inloc import InLocDataset
from .io import FormatError, atomic_h5, list_h5_names, open_h5, require_file, write_group
from .render import render
from .render_image_net import load_render_image_net
from .rendernet import checkpoint_teachers, load_checkpoint, load_model
from .teachers.global_descriptors import GlobalModel
from .virtual_sources import Describer, SourceProvider
from .virtual_sources import default_conf as source_conf

MODES = ("rendernet", "projected", "render_image")
GEOMETRY_FILE = "virtual-geometry.h5"
REPORT_FILE = "virtual-db-report.json"
# The verdicts of the validity checks of the views this folder's build record asked for, so that a row rebuilt
# (VA, VA + PR and the augmented rows share a folder) does not check again the views it rejected: at InLoc's scale
# that is minutes a row. Our own JSON: {"hloc_rendernet": VALIDITY_STEP, "key": sha256 of the build record and
# the virtual-views conf, "views": {name: {"pose", "valid", "free", "reason"}}}.
VALIDITY_FILE = "virtual-validity.json"
VALIDITY_STEP = "virtual_view_validity"

default_conf = {
    "mode": "rendernet",
    **source_conf,              # the sources and RenderNet_L's descriptors (virtual_sources.default_conf)
    "min_keypoints": 1,         # views with fewer projected keypoints are skipped (logged)
    # rendernet and projected modes, global descriptor: 'rendernet_g' (RenderNet_G, the paper) or 'teacher' (the
    # fitted global model on the view's local features: VLAD of its keypoint descriptors, GeM of its map; the
    # revised ones of RenderNet_L in rendernet mode, the projected ones in projected mode, which then needs no
    # checkpoint)
    "global_descriptor": "rendernet_g",
    "global_target": None,      # None: from the checkpoint, else by dimension; 'raw' or 'whitened' to force
    "validate": True,           # virtual_views.filter_valid on the views (sampled or from a file)
    "render": {},               # render conf, over the checkpoint's conf['render'] (if any)
    "teacher": {"name": "xfeat", "max_keypoints": 4096, "detection_threshold": 0.05},  # render_image mode
    "device": None,             # None: cuda where available
}
GLOBAL_DESCRIPTORS = ("rendernet_g", "teacher")


def _pose_key(view: dict) -> str:
    return provenance.canonical({"camera": view["camera"],
                                 "cam_from_world": np.asarray(view["cam_from_world"], np.float64).tolist()})


def _validated(views: list[dict], dataset, vconf: dict, path: Path, build: dict) -> tuple[list[dict], dict]:
    """:func:`virtual_views.filter_valid` of views, with the verdicts recorded in path (:data:`VALIDITY_FILE`) by
    earlier runs of the same build record and conf taken as they are; the new verdicts are added to it. A file of
    that name that is not ours is refused, never read or replaced; one of another record is started over."""
    key = provenance.sha256_of({"build": build, "virtual_conf": vconf})
    cached = {}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            data = {"error": f"{type(e).__name__}: {e}"}
        if not isinstance(data, dict) or data.get("hloc_rendernet") != VALIDITY_STEP:
            why = data.get("error", "no marker of ours") if isinstance(data, dict) else "not a JSON object"
            raise provenance.ProvenanceError(f"{path} exists but is not a validity file of this package ({why}): "
                                             "it is never overwritten; move it away or use another --outputs folder")
        if data.get("key") == key and isinstance(data.get("views"), dict):
            cached = data["views"]
    poses = {v["name"]: _pose_key(v) for v in views}
    known = {n: cached[n] for n, pose in poses.items() if n in cached and cached[n].get("pose") == pose}
    if known:
        logger.info("Validity of %d of the %d views read from %s.", len(known), len(views), path)
    kept, report = vv.filter_valid(views, dataset, vconf, known=known)
    if len(known) < len(views):
        entries = {**cached, **{n: {"pose": pose, **{k: report["views"][n][k] for k in ("valid", "free", "reason")}}
                                for n, pose in poses.items()}}
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"hloc_rendernet": VALIDITY_STEP, "key": key, "views": entries}, default=float))
        os.replace(tmp, path)
    return kept, report


# ---------------------------------------------------------------------------------------------
# Main


def _done_names(paths: list[Path]) -> set[str]:
    done = None
    for p in paths:
        names = {n for n in list_h5_names(p) if n.startswith(vv.VIRTUAL_PREFIX)} if p.exists() else set()
        done = names if done is None else done & names
    return done or set()


def global_source_of(mode: str, conf: dict) -> str:
    """Where a mode's global descriptor comes from (the groups' ``global_source`` attribute)."""
    if mode == "render_image":
        return "teacher on the synthesised image"
    return "teacher" if conf["global_descriptor"] == "teacher" else "rendernet_g"


def _check_existing(features: Path, done: set[str], mode: str, teacher: Optional[str], global_source: str = None):
    """Existing virtual groups must come from the same mode, local teacher and global descriptor source."""
    if not done:
        return
    with open_h5(features, what="features file") as fd:
        name = sorted(done)[0]
        attrs = fd[name].attrs
        m, t, g = attrs.get("rendernet_mode"), attrs.get("local_teacher"), attrs.get("global_source")
    if g is not None and global_source is not None and str(g) != global_source:
        raise ValueError(f"features file {features} already holds virtual views whose global descriptor comes from "
                         f"{g!r} (e.g. {name!r}); this run's from {global_source!r}: use a copy of the file, or "
                         "overwrite")
    if m is not None and str(m) != mode:
        raise ValueError(f"features file {features} already holds virtual views built in mode {m!r} (e.g. {name!r}); "
                         f"this run is in mode {mode!r}: write the ablation into a copy of the file, or overwrite")
    if t is not None and teacher is not None and str(t) != str(teacher):
        raise ValueError(f"features file {features} already holds virtual views of local teacher {t!r} (e.g. "
                         f"{name!r}), this checkpoint's teacher is {teacher!r}")


def record(conf: dict, features_record: dict, global_record: dict, global_model: Path, checkpoint: Optional[Path],
           dataset_root: Path, views: list[dict]) -> dict:
    """The provenance record of a build: in virtual-geometry.h5 and the report, and appended to the ``derived`` list
    of features.h5 / global-feats.h5 (the views change what those files are: downstream steps see a new identity).
    Inputs: the real files' records (without what was derived from them), the fitted model, the checkpoint's sha256,
    the dataset root and the views (their sha256)."""
    return provenance.make_record("build_virtual_db", conf, {
        "features": "record:" + provenance.record_hash(provenance.base_record(features_record)),
        "global_features": "record:" + provenance.record_hash(provenance.base_record(global_record)),
        "global_model": provenance.file_identity(global_model),
        "checkpoint": provenance.checkpoint_identity(checkpoint),
        "dataset": provenance.root_identity(dataset_root) if dataset_root is not None else None,
        "views": {"sha256": provenance.sha256_of(views), "count": len(views)}})


def _prepare_in_place(path: Path, rec: dict, build: dict, overwrite: bool, what: str) -> dict:
    """The record to write into a real file the views go into: its own with this build derived. Virtual views of
    another build (or of none recorded) are refused unless overwrite, which removes them (and their entry)."""
    derived = rec.get("derived") or []
    has_virtual = any(n.startswith(vv.VIRTUAL_PREFIX) for n in list_h5_names(path))
    other = [d for d in derived if not provenance.same(d, build)]
    if other or (has_virtual and not derived):
        diff = provenance.first_difference(other[-1], build) if other else "virtual views without a build record"
        if not overwrite:
            raise provenance.ProvenanceError(f"{what} {path} already holds virtual views of another build ({diff}): "
                                             f"{provenance.HOW}")
        base = provenance.base_record(rec)
        with atomic_h5(path, base, what) as out:
            for name in [n for n in out.fd if n + "/" == vv.VIRTUAL_PREFIX]:
                del out.fd[name]
        rec = base
    return provenance.with_derived(rec, build)


def main(dataset_dir: Optional[Path], features: Path, global_features: Path, checkpoint: Optional[Path],
         outputs: Path, mode: str = "rendernet", poses: Optional[Path] = None, overwrite: bool = False,
         conf: Optional[dict] = None, views: Optional[list[dict]] = None, dataset=None, floors=None,
         virtual_conf: Optional[dict] = None, global_model: Optional[Path] = None,
         max_views: Optional[int] = None) -> Path:
    """Build the virtual database; returns the path of ``outputs / virtual-geometry.h5``.

    dataset: an InLocDataset-like object (default ``InLocDataset(dataset_dir, cache_dir=outputs)``);
    views: the virtual views to build (dicts as :func:`virtual_views.sample_poses` returns), else those of
        ``poses`` (a :func:`virtual_views.poses_from_file` file), else sampled on ``floors`` with
        ``virtual_conf``; validated with filter_valid unless ``conf['validate']`` is False;
    max_views: build at most this many (after skipping the done ones), e.g. for a smoke test.
    """
    conf = {**merge_conf(default_conf, conf, "build_virtual_db", whole=("teacher",)), "mode": mode}
    if mode not in MODES:
        raise ValueError(f"Unknown mode {mode!r} (expected one of {MODES})")
    if conf["global_descriptor"] not in GLOBAL_DESCRIPTORS:
        raise ValueError(f"global_descriptor must be one of {GLOBAL_DESCRIPTORS}, not {conf['global_descriptor']!r}")
    global_source = global_source_of(mode, conf)
    features, global_features, outputs = Path(features), Path(global_features), Path(outputs)
    require_file(features, "features file")
    require_file(global_features, "global features file")
    global_model_path = Path(global_model) if global_model is not None else \
        filenames.global_model(global_features)
    if not global_model_path.is_file():
        raise FileNotFoundError(f"fitted global model not found: {global_model_path} (extract_global saves it beside "
                                f"{global_features}; pass global_model otherwise)")
    gmodel = GlobalModel.load(global_model_path)
    outputs.mkdir(parents=True, exist_ok=True)
    geometry = outputs / GEOMETRY_FILE
    frec = provenance.check_owned(features, ("extract_features",), "features file")
    grec = provenance.check_owned(global_features, ("extract_global",), "global features file")
    fref = reference_group(features, "features file", ("keypoints", "descriptors"))
    gref = reference_group(global_features, "global features file", ("global_descriptor",))
    if gref["shapes"]["global_descriptor"] != (gmodel.dim,):
        raise FormatError(f"global features file {global_features}: real descriptors are "
                          f"{gref['shapes']['global_descriptor']}, the fitted model {global_model_path} gives "
                          f"({gmodel.dim},): they do not belong together")

    device = torch.device(conf["device"] or ("cuda" if torch.cuda.is_available() else "cpu"))
    needs_net = mode == "rendernet" or mode == "render_image" or conf["global_descriptor"] == "rendernet_g"
    net, ckpt, target, teacher_names = None, {}, None, {}
    if mode == "render_image":
        net, ckpt = load_render_image_net(checkpoint)
        check_teachers(ckpt, Path(checkpoint), features, fref, gmodel, global_model_path, net.conf)
    elif needs_net:
        if checkpoint is None:
            raise ValueError(f"mode {mode!r} needs a RenderNet checkpoint (projected mode without one: "
                             "conf global_descriptor='teacher')")
        require_file(Path(checkpoint), "RenderNet checkpoint")
        if (load_checkpoint(checkpoint).get("model_conf") or {}).get("architecture") == "render_image":
            raise ValueError(f"{checkpoint} is a RenderImageNet checkpoint: use it with mode 'render_image'")
        net, ckpt = load_model(checkpoint)
        uses_g = global_source == "rendernet_g"
        check_teachers(ckpt, Path(checkpoint), features, fref, gmodel, global_model_path, net.conf, uses_g)
        trained_form = ((ckpt.get("conf") or {}).get("loss") or {})
        if mode == "rendernet" and trained_form.get("local_at") == "keypoints" and \
                trained_form.get("keypoint_form", conf["local_descriptors"]) != conf["local_descriptors"]:
            logger.warning("%s was trained for local_descriptors %r, the database uses %r.", checkpoint,
                           trained_form.get("keypoint_form"), conf["local_descriptors"])
        if uses_g:
            target = global_target(ckpt, net.conf, gmodel, conf["global_target"], checkpoint)
            if target == "whitened":
                match_global_space(net, ckpt, gmodel, global_model_path, checkpoint)
            logger.info("RenderNet_G's target is the %s global descriptor%s.", target,
                        ": whitened with the database's global model" if target == "raw" else "")
        else:  # RenderNet_G is not used: its teacher and space need not be the database's
            logger.info("Global descriptors of the virtual views: the database's %s on their local descriptors.",
                        gmodel.kind)
    if net is not None:
        net = net.to(device).eval()
    teacher_names = checkpoint_teachers(ckpt)
    local_teacher = teacher_names.get("local") or local_teacher_of(fref)[0]
    render_conf = {**((ckpt.get("conf") or {}).get("render") or {}), **conf["render"]}

    if dataset is None:
        if dataset_dir is None:
            raise ValueError("Give dataset_dir or dataset")
        dataset = InLocDataset(dataset_dir, cache_dir=outputs)

    # The views, done ones first skipped (cheap), then validated.
    if views is None:
        views = vv.poses_from_file(poses) if poses is not None else \
            vv.sample_poses(dataset, floors, vv.resolve_conf(virtual_conf))
    views = list(views)
    total = len(views)
    build = record(conf, frec, grec, global_model_path, checkpoint, getattr(dataset, "root", dataset_dir), views)
    report_path = outputs / REPORT_FILE
    provenance.prepare(geometry, build, overwrite, "virtual geometry file")
    provenance.prepare(report_path, build, overwrite, "virtual database report")
    frec = _prepare_in_place(features, frec, build, overwrite, "features file")
    grec = _prepare_in_place(global_features, grec, build, overwrite, "global features file")
    done = _done_names([features, global_features, geometry])  # only under matching records (checked above)
    _check_existing(features, done & {v["name"] for v in views}, mode, local_teacher, global_source)
    todo = [v for v in views if v["name"] not in done]
    skipped_done = total - len(todo)
    report = {"mode": mode, "total": total, "skipped_done": skipped_done,
              "render": render_conf}  # what the views were rendered with (figures.main draws I_p with it)
    if conf["validate"] and todo:
        if skipped_done:  # filter_valid's counts below are of these views only
            logger.info("Validating the %d views not built yet.", len(todo))
        todo, vreport = _validated(todo, dataset, vv.resolve_conf(virtual_conf), outputs / VALIDITY_FILE, build)
        report["validity"] = {k: v for k, v in vreport.items() if k != "views"}
    report["valid"] = len(todo)
    if max_views is not None:
        todo = todo[:max_views]
    logger.info("Virtual views: %d in all, %d already built (skipped), %d to build in mode %r.",
                total, skipped_done, len(todo), mode)

    provider = SourceProvider(dataset, features, conf, device, local_teacher)
    describer = Describer(mode, net, gmodel, target, conf, device)
    ck_name = str(checkpoint) if checkpoint is not None else ""
    written, few, t0 = 0, [], time.perf_counter()
    files = [atomic_h5(geometry, build, "virtual geometry file"),
             atomic_h5(global_features, grec, "global features file"),
             atomic_h5(features, frec, "features file")] if todo else []
    with contextlib.ExitStack() as stack:  # crash-safe writes (io.atomic_h5); a view is done when in all three
        geo_out, glob_out, feat_out = [stack.enter_context(f) for f in files] or (None, None, None)
        for view in tqdm(todo, desc=f"virtual views ({mode})", smoothing=0.1):
            name, camera, T = view["name"], view["camera"], np.asarray(view["cam_from_world"], np.float64)
            src_names = provider.choose(view)
            sources = [provider.get(n) for n in src_names]
            out = render(camera, T, sources, render_conf)
            M = len(out["keypoints"])
            if M < conf["min_keypoints"]:
                few.append(name)
                logger.warning("Virtual view %s: %d projected keypoints (< %d): skipped.", name, M,
                               conf["min_keypoints"])
                continue
            desc, glob, dense = describer(out, camera)
            kp = out["keypoints"].cpu().numpy().astype(np.float32)
            feats = {"keypoints": cast_like(kp, fref["dtypes"], "keypoints"),
                     "descriptors": cast_like(desc.astype(np.float32), fref["dtypes"], "descriptors"),
                     "scores": cast_like(out["scores"].cpu().numpy().astype(np.float32), fref["dtypes"], "scores"),
                     "image_size": cast_like(np.array([camera["width"], camera["height"]], np.int64), fref["dtypes"],
                                         "image_size")}
            if "dense_descriptors" in fref["dtypes"] and dense is not None:
                feats["dense_descriptors"] = cast_like(dense.astype(np.float32), fref["dtypes"], "dense_descriptors")
            unc = fref["uncertainty"]
            attrs = {"rendernet_mode": mode, "checkpoint": ck_name, "local_teacher": str(local_teacher or ""),
                     "global_teacher": gmodel.kind, "global_source": global_source}
            geo = {"points3d": out["points3d"].cpu().numpy().astype(np.float32),
                   "camera": np.asarray(camera["params"], np.float64),
                   "cam_from_world": T,
                   "sources": np.array(src_names, dtype=h5py.string_dtype()),
                   "source_index": out["source"].cpu().numpy().astype(np.int32),
                   "source_keypoint": out["source_keypoint"].cpu().numpy().astype(np.int32)}
            cam_attrs = {"model": camera["model"], "width": int(camera["width"]), "height": int(camera["height"])}
            write_group(geo_out.fd, name, geo, attrs={"mode": mode, "floor": str(view.get("floor") or ""),
                                              "scan": str(view.get("scan") or "")},
                        dataset_attrs={"camera": cam_attrs})
            write_group(glob_out.fd, name, {"global_descriptor": cast_like(glob.astype(np.float32), gref["dtypes"],
                                                              "global_descriptor")}, attrs=attrs)
            write_group(feat_out.fd, name, feats, attrs=attrs,
                        dataset_attrs={"keypoints": {"uncertainty": unc}} if unc is not None else None)
            written += 1
            for dst in (geo_out, glob_out, feat_out):
                dst.tick()
            del out, sources, desc, glob, dense, feats, geo
    dt = time.perf_counter() - t0
    report.update({"written": written, "skipped_few_keypoints": few,
                   "seconds_per_view": dt / written if written else None})
    logger.info("Virtual database (%s): wrote %d views (%.2f s each), skipped %d already built and %d with too few "
                "keypoints; %d of the %d views not built before were valid. Geometry in %s.", mode, written,
                dt / max(written, 1), skipped_done, len(few), report["valid"], total - skipped_done, geometry)
    if written or not report_path.exists():  # a run that only found done views keeps the report of the build
        provenance.write_text(report_path, json.dumps(report, indent=1, default=float), build)
    return geometry


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="InLoc-layout dataset root")
    parser.add_argument("--features", type=Path, required=True, help="the real database's features.h5")
    parser.add_argument("--global_features", type=Path, required=True, help="the real database's global-feats.h5")
    parser.add_argument("--global_model", type=Path, help="fitted global model (default: beside global_features)")
    parser.add_argument("--checkpoint", type=Path, help="RenderNet (or RenderImageNet for render_image) checkpoint")
    parser.add_argument("--outputs", type=Path, required=True)
    parser.add_argument("--mode", default="rendernet", choices=MODES)
    parser.add_argument("--global_descriptor", default=default_conf["global_descriptor"], choices=GLOBAL_DESCRIPTORS)
    parser.add_argument("--poses", type=Path, help="virtual views from this file instead of sampling")
    parser.add_argument("--virtual_conf", type=Path, help="virtual views YAML (default: confs/virtual_views.yaml)")
    parser.add_argument("--floors", nargs="*")
    parser.add_argument("--num_sources", type=int, default=default_conf["num_sources"])
    parser.add_argument("--no_validate", action="store_true")
    parser.add_argument("--max_views", type=int)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    main(args.dataset, args.features, args.global_features, args.checkpoint, args.outputs, args.mode, args.poses,
         args.overwrite, {"global_descriptor": args.global_descriptor, "num_sources": args.num_sources,
                          "validate": not args.no_validate},
         floors=args.floors, virtual_conf=vv.load_conf(args.virtual_conf), global_model=args.global_model,
         max_views=args.max_views)
