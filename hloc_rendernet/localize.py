"""Baseline localization: retrieval -> matches -> 2D-3D from per-pixel 3D -> PnP.

What hloc's ``localize_inloc`` does, for any dataset whose database views give per-pixel
3D (InLoc cutouts, ScanNet frames, our generated buildings): for each query, all retrieved
database images with at least ``skip_matches`` matches are pooled into one PnP problem
(pycolmap's LO-RANSAC + refinement). The world point of each database keypoint is sampled from its view's
per-pixel 3D once per database, one view at a time, into a points file beside features.h5 (:mod:`db_points`,
built by :func:`main` for the views the pairs retrieve), not once per pair; the same values, so the same poses.
Differences to localize_inloc, on purpose:
- 0.5 is added to keypoints before PnP (COLMAP's pixel convention; localize_inloc skips it);
- the query camera comes from the dataset (queries_with_intrinsics.txt or the iPhone 7 rule
  scaled to the image width), and the RANSAC threshold scales with the query width
  (48 px at 4032 px, as InLoc);
- logs are JSON, and a query without usable matches is logged as failed instead of crashing.
``hypotheses: per_view`` (the VA rows' conf, not localize_inloc's) adds one RANSAC per retrieved view to the
pooled one and keeps the pose most pooled correspondences agree with (:func:`estimate_pose`).

View augmentation (VA, the RenderNet paper): the pairs may name virtual views (``virtual/...``, built by
:mod:`build_virtual_db` into the same features.h5). Their 2D-3D correspondences come from
``virtual-geometry.h5`` (``points3d`` of each keypoint, by keypoint index) instead of a per-pixel 3D map; real
and virtual views are pooled into the one PnP of the query (:class:`Database3D`).

Pose refinement (PR): with a :class:`~hloc_rendernet.pose_refinement.PoseRefiner`, each localized query's
coarse pose is refined by a virtual view rendered at it (see that module for the rule that keeps a refined
pose); the log keeps the coarse pose and inliers (``coarse``) and each round (``refinement``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from . import db_points, filenames, logger, provenance
from .datasets.inloc import InLocDataset, view_floor
from .db_points import interpolate_xyz
from .geometry import reprojection_inliers, rotmat_to_qvec
from .io import VIRTUAL_PREFIX, FormatError, find_pair, open_h5, parse_retrieval, require_file, write_poses
from .match_features import made_from
from .pose_refinement import PoseRefiner

confs = {
    "inloc": {
        "skip_matches": 10,  # drop a retrieved image with fewer matches (localize_inloc's skip_matches)
        "ransac_max_error_at_4032": 48.0,  # px at 4032 px width, scaled with the query width
        "min_correspondences": 6,
        "min_inliers": 6,  # fewer inliers than this: the query is a failure
        "ransac_seed": 0,
        "fallback_to_retrieved": False,  # write the top retrieved view's pose for failures
        # "pooled": one RANSAC over all correspondences (localize_inloc's). "per_view": also one RANSAC per
        # retrieved view, every hypothesis scored on the pooled correspondences (see estimate_pose).
        "hypotheses": "pooled",
        "refine_iterations": 3,  # per_view: re-select the pooled inliers and refine, at most this many times
        # per_view: the inlier ratio a view's own RANSAC is sized for (COLMAP caps its trials at what this ratio
        # needs for the RANSAC confidence: 4,300 at 0.2); None: the pooled RANSAC's (pycolmap's 0.1: 10,000).
        # 0.2 chosen on the demo seeds 0-2 (docs/design.md): the same tables, 0.63-0.65 x the PnP time (docs/cost.md)
        "per_view_min_inlier_ratio": 0.2,
    },
}


class Database3D:
    """3D world points of database keypoints: stored or per-pixel 3D for real views, stored points for virtual ones.

    points3d: a database points file (:mod:`db_points`, kept open): real views' points are read from it and
    from nothing else. Without one, world_xyz: name -> (H, W, 3) world 3D map of a real view, read and sampled
    per call (once per pair). virtual_geometry: the ``virtual-geometry.h5`` of :mod:`build_virtual_db` (kept
    open), or None. Close with :meth:`close`.
    """

    def __init__(self, world_xyz, virtual_geometry: Path | None = None, points3d: Path | None = None):
        self.world_xyz = world_xyz
        self.geometry = self.stored = None
        if virtual_geometry is not None:
            require_file(Path(virtual_geometry), "virtual geometry file")
            self.geometry = open_h5(virtual_geometry, what="virtual geometry file")
        if points3d is not None:
            self.stored = db_points.DatabasePoints(points3d)

    def points(self, name: str, keypoints: np.ndarray, idx: np.ndarray,
               features: str = "the features file") -> tuple[np.ndarray, np.ndarray]:
        """(points (n, 3), valid (n,)) of the keypoints idx (n,) of view name (keypoints (N, 2) of its group in
        the features file ``features``)."""
        if not name.startswith(VIRTUAL_PREFIX):
            if self.stored is not None:
                return self.stored.points(name, keypoints, idx, features)
            return interpolate_xyz(self.world_xyz(name), keypoints[idx])
        if self.geometry is None:
            raise KeyError(f"retrieved virtual view {name!r} but no virtual geometry file was given")
        if name not in self.geometry:
            raise KeyError(f"virtual view {name!r} is not in virtual geometry file {self.geometry.filename}")
        p3d = self.geometry[name]["points3d"]
        if len(p3d) != len(keypoints):
            raise FormatError(f"virtual view {name!r}: {len(p3d)} points in {self.geometry.filename} but "
                              f"{len(keypoints)} keypoints in the features file: they were not built together")
        pts = p3d[()].astype(np.float64)[idx]
        return pts, np.isfinite(pts).all(1)

    def close(self):
        for fd in (self.geometry, self.stored):
            if fd is not None:
                fd.close()


def _pose_dict(T: np.ndarray) -> dict:
    return {"qvec": rotmat_to_qvec(T[:3, :3]).tolist(), "tvec": T[:3, 3].tolist()}


def ransac_max_error(camera: dict, conf: dict) -> float:
    """The PnP RANSAC's inlier threshold (px) for a query camera: ``ransac_max_error_at_4032`` scaled to its width."""
    return conf["ransac_max_error_at_4032"] * camera["width"] / 4032.0


HYPOTHESES = ("pooled", "per_view")


def _colmap_camera(camera: dict) -> pycolmap.Camera:
    return pycolmap.Camera(model=camera["model"], width=camera["width"], height=camera["height"],
                           params=camera["params"])


def _estimation_options(camera: dict, conf: dict) -> pycolmap.AbsolutePoseEstimationOptions:
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = ransac_max_error(camera, conf)
    options.ransac.random_seed = conf["ransac_seed"]
    return options


def _matrix(rigid) -> np.ndarray:
    T = np.eye(4)
    T[:3] = rigid.matrix()
    return T


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, camera: dict, conf: dict,
                  groups: np.ndarray | None = None):
    """PnP with pycolmap on hloc-convention 2D points (N, 2) and world points (N, 3).

    groups: (N,) the retrieved view of each correspondence, used by ``conf["hypotheses"] == "per_view"``
    (:func:`_best_of_views`); ignored by "pooled".
    Returns (cam_from_world 4 x 4, inlier mask (N,)) or None when PnP fails.
    """
    if conf.get("hypotheses", "pooled") not in HYPOTHESES:
        raise ValueError(f"Unknown hypotheses {conf['hypotheses']!r} in the localization conf (one of {HYPOTHESES})")
    if len(points2d) < conf["min_correspondences"]:
        return None
    ret = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(points2d + 0.5, dtype=np.float64),
        np.ascontiguousarray(points3d, dtype=np.float64), _colmap_camera(camera), _estimation_options(camera, conf))
    pooled = None if ret is None else (_matrix(ret["cam_from_world"]), np.asarray(ret["inlier_mask"], bool))
    if conf.get("hypotheses", "pooled") == "per_view" and groups is not None:
        pooled = _best_of_views(points2d, points3d, groups, camera, conf, pooled)
    if pooled is None or pooled[1].sum() < conf["min_inliers"]:
        return None
    return pooled


def _best_of_views(points2d, points3d, groups, camera, conf, pooled):
    """The pooled RANSAC's pose or one of a RANSAC per view: the one most pooled correspondences agree with.

    Why: with 40 views pooled, the true pose's inliers can be under 1% of the correspondences, and a RANSAC of
    10,000 three-point samples then rarely draws an all-inlier sample and returns a smaller consensus. Within
    one view the inlier ratio is that view's, so its RANSAC finds the pose that view supports. Each
    hypothesis is scored by its inliers among *all* correspondences (the pooled RANSAC's own objective), and the
    winner refined on them (pycolmap, inliers re-selected after each refinement).
    points2d (N, 2), points3d (N, 3), groups (N,); pooled: the pooled RANSAC's (T, mask) or None.
    """
    max_error = ransac_max_error(camera, conf)
    cam, options = _colmap_camera(camera), _estimation_options(camera, conf)
    if conf.get("per_view_min_inlier_ratio") is not None:
        # Why: a wrong view has almost no inliers and its RANSAC runs all its trials (most of the per-view cost);
        # a view that can win has a ratio far above pycolmap's 0.1, and COLMAP sizes its trials from this ratio.
        options.ransac.min_inlier_ratio = float(conf["per_view_min_inlier_ratio"])
    p2d = np.ascontiguousarray(points2d + 0.5, dtype=np.float64)
    p3d = np.ascontiguousarray(points3d, dtype=np.float64)
    candidates = [pooled[0]] if pooled is not None else []
    # a view's RANSAC has at most as many inliers as correspondences: below min_inliers it cannot give a hypothesis
    enough = max(conf["min_correspondences"], conf["min_inliers"])
    views, counts = np.unique(groups, return_counts=True)
    for g in views[counts >= enough]:
        idx = np.flatnonzero(groups == g)
        ret = pycolmap.estimate_absolute_pose(p2d[idx], p3d[idx], cam, options)
        if ret is not None and ret["num_inliers"] >= conf["min_inliers"]:
            candidates.append(_matrix(ret["cam_from_world"]))
    if not candidates:
        return None
    agree = reprojection_inliers(np.stack(candidates), points2d, points3d, camera, max_error)  # (K, N) in one go
    best = int(np.argmax(agree.sum(1)))  # first of the best: the pooled RANSAC's pose on a tie
    if best == 0 and pooled is not None:
        return pooled
    T, inliers = candidates[best], agree[best]
    for _ in range(conf.get("refine_iterations", 3)):
        ref = pycolmap.refine_absolute_pose(pycolmap.Rigid3d(T[:3]), p2d, p3d, inliers, cam)
        if ref is None:
            break
        T_new = _matrix(ref["cam_from_world"])
        new_inliers = reprojection_inliers(T_new, points2d, points3d, camera, max_error)
        if new_inliers.sum() < inliers.sum():  # the refinement must not lose the consensus it started from
            break
        stable = np.array_equal(new_inliers, inliers)
        T, inliers = T_new, new_inliers
        if stable:
            break
    return T, inliers


def correspondences_from_retrieved(query: str, retrieved: list[str], world_xyz, feature_file, match_file,
                                   skip_matches: int, query_keypoints: np.ndarray):
    """Pool 2D-3D correspondences of a query over its retrieved views.

    world_xyz: a :class:`Database3D`, or name -> per-pixel world 3D (H, W, 3) of a database view, read on
    demand. Returns (points2d (N,2), points3d (N,3), source index (N,), per-view log list).
    """
    db3d = world_xyz if isinstance(world_xyz, Database3D) else Database3D(world_xyz)
    p2d, p3d, source, per_view = [], [], [], []
    for i, name in enumerate(retrieved):
        try:
            pair, reverse = find_pair(match_file, query, name)
        except KeyError as e:
            raise KeyError(f"{e.args[0]} (retrieved for query {query})") from None
        m = match_file[pair]["matches0"][()].astype(np.int64)
        if reverse:  # stored as (db, query): invert the mapping
            idx_db = np.where(m > -1)[0]
            idx_q = m[idx_db]
        else:
            idx_q = np.where(m > -1)[0]
            idx_db = m[idx_q]
        entry = {"name": name, "matches": int(len(idx_q)), "used": False}
        per_view.append(entry)
        if len(idx_q) == 0 or (skip_matches and len(idx_q) < skip_matches):
            continue
        kp_db = feature_file.get(f"{name}/keypoints")  # one HDF5 lookup (each costs ~1 ms on a loaded core)
        if kp_db is None:
            raise KeyError(f"retrieved image {name!r} is not in features file {feature_file.filename}")
        kp_db = kp_db[()].astype(np.float64)
        xyz, valid = db3d.points(name, kp_db, idx_db, feature_file.filename)
        entry.update(used=True, with_3d=int(valid.sum()))
        p2d.append(query_keypoints[idx_q[valid]])
        p3d.append(xyz[valid])
        source.append(np.full(int(valid.sum()), i))
    if not p2d:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, int), per_view
    return np.concatenate(p2d), np.concatenate(p3d), np.concatenate(source), per_view


def localize_query(query: str, camera: dict, retrieved: list[str], world_xyz, feature_file, match_file,
                   conf: dict, refiner=None) -> dict:
    """Localize one query; returns its log entry (with 'cam_from_world' 4 x 4 on success).

    world_xyz: a :class:`Database3D` or a per-pixel 3D reader; refiner: a PoseRefiner (PR) or None.
    """
    start = time.perf_counter()
    if query not in feature_file:
        raise KeyError(f"query {query!r} is not in features file {feature_file.filename}")
    kpq = feature_file[query]["keypoints"][()].astype(np.float64)
    p2d, p3d, source, per_view = correspondences_from_retrieved(
        query, retrieved, world_xyz, feature_file, match_file, conf["skip_matches"], kpq)
    log = {"retrieved": per_view, "num_matches": int(sum(v["matches"] for v in per_view)),
           "num_correspondences": int(len(p2d)), "camera": camera}
    ret = estimate_pose(p2d, p3d, camera, conf, groups=source)
    if ret is None:
        log.update(success=False, num_inliers=0,
                   reason="no usable matches" if len(p2d) < conf["min_correspondences"] else "PnP failed")
    else:
        T, inliers = ret
        per_source = np.bincount(source[inliers], minlength=len(retrieved))
        for i, v in enumerate(per_view):
            v["inliers"] = int(per_source[i])
        log.update(success=True, num_inliers=int(inliers.sum()), cam_from_world=T, **_pose_dict(T))
        log["num_virtual_inliers"] = int(sum(v.get("inliers", 0) for v in per_view
                                             if v["name"].startswith(VIRTUAL_PREFIX)))
        if refiner is not None:
            log["coarse"] = {"num_inliers": log["num_inliers"], **_pose_dict(T)}
            best = max(per_view, key=lambda v: v.get("inliers", 0))
            grp = feature_file[query]
            qfeats = {k: grp[k][()] for k in ("keypoints", "descriptors", "scores", "image_size") if k in grp}
            qfeats.setdefault("image_size", np.array([camera["width"], camera["height"]]))
            qfeats.setdefault("scores", np.ones(len(kpq), np.float32))
            t_pr = time.perf_counter()
            pooled = {"points2d": p2d, "points3d": p3d, "max_error": ransac_max_error(camera, conf)}
            T_ref, n_ref, rounds = refiner.refine(qfeats, camera, T, log["num_inliers"], view_floor(best["name"]),
                                                  estimate_pose, conf, pooled)
            log["refinement"] = rounds
            log["refinement_time_s"] = time.perf_counter() - t_pr
            log.update(num_inliers=n_ref, cam_from_world=T_ref, **_pose_dict(T_ref))
    log["time_s"] = time.perf_counter() - start
    return log


def record(dataset_dir, retrieval: Path, features: Path, matches: Path, conf: dict, virtual_geometry=None,
           refiner=None, backend: str = "own") -> dict:
    """The provenance record of a results file and its logs (sidecars): conf, backend, and the identities of the
    dataset, the pairs, features, matches, virtual geometry and the refiner's conf and checkpoint."""
    ckpt = getattr(refiner, "checkpoint", None)
    return provenance.make_record("localize", {"conf": conf, "backend": backend,
                                               "refinement": getattr(refiner, "conf", None) if refiner else None}, {
        "dataset": provenance.root_identity(dataset_dir) if dataset_dir is not None else None,
        "retrieval": provenance.file_identity(retrieval), "features": provenance.file_identity(features),
        "matches": provenance.file_identity(matches), "virtual_geometry": provenance.file_identity(virtual_geometry),
        "refiner_checkpoint": provenance.checkpoint_identity(ckpt) if ckpt else None})


def check_inputs(retrieval: Path, features: Path, matches: Path):
    """The matches were made from these features (their provenance records), else ProvenanceError naming both."""
    rec = provenance.read_record(matches)
    if rec is None or rec.get("step") != "match_features":
        return  # a matches file of hloc's without our sidecar, or made by hand: nothing to check against
    diff = made_from(rec, features)
    if diff is not None:
        raise provenance.ProvenanceError(f"matches file {matches} was not made from features file {features} "
                                         f"({diff}): match again with these features")


def main(dataset_dir: Path, retrieval: Path, features: Path, matches: Path, results: Path,
         skip_matches: int | None = None, conf: dict | None = None, dataset=None,
         virtual_geometry: Path | None = None, refiner=None, overwrite: bool = False,
         points3d: Path | None = None) -> Path:
    """Localize every query of a pairs file; writes ``results`` and ``{results}_logs.json``.

    dataset: anything with ``query_camera(name)``, ``world_xyz(name)`` (per-pixel world 3D of a
    database view) and ``database_view(name)``; an InLocDataset of ``dataset_dir`` by default.
    virtual_geometry: the ``virtual-geometry.h5`` of the virtual views the pairs name (VA);
    refiner: a :class:`~hloc_rendernet.pose_refinement.PoseRefiner` (PR).
    The matches must have been made from ``features`` (their provenance records, :func:`check_inputs`); the results
    and logs carry a record (:func:`record`): existing ones of the same record are reused, of another record
    refused unless overwrite.
    points3d: the database points file of the real views (:mod:`db_points`; default: beside ``features``); the
    real views the pairs retrieve are added to it first where missing or stale, each view's 3D read once.
    """
    conf = {**confs["inloc"], **(conf or {})}
    if skip_matches is not None:
        conf["skip_matches"] = skip_matches
    retrieval_dict = parse_retrieval(retrieval)
    if not retrieval_dict:
        raise FormatError(f"retrieval pairs file {retrieval} has no pairs")
    check_inputs(retrieval, features, matches)
    logs_path = filenames.logs(results)
    rec = record(getattr(dataset, "root", dataset_dir), retrieval, features, matches, conf, virtual_geometry, refiner)
    if provenance.prepare_all([Path(results), logs_path], rec, overwrite, "results file") == "reuse":
        # Why not recompute: at InLoc's scale one row's PnP is 10-40 minutes, and a rerun lists finished rows
        logger.info("Reusing %s and its logs (same conf and inputs; pass overwrite to localize again).", results)
        return Path(results)
    if dataset is None:
        dataset = InLocDataset(dataset_dir)
    poses, logs = {}, {"features": str(features), "matches": str(matches), "retrieval": str(retrieval),
                       "virtual_geometry": str(virtual_geometry) if virtual_geometry else None,
                       "refinement": refiner.conf if refiner is not None else None, "conf": conf, "loc": {}}
    real = sorted({r for rs in retrieval_dict.values() for r in rs if not r.startswith(VIRTUAL_PREFIX)})
    if real:
        points3d = db_points.main(features, dataset.world_xyz, real, points3d,
                                  dataset_root=getattr(dataset, "root", dataset_dir))
    db3d = Database3D(dataset.world_xyz, virtual_geometry, points3d if real else None)
    with open_h5(features, what="features file") as feature_file, open_h5(matches, what="matches file") as match_file:
        for query, retrieved in tqdm(retrieval_dict.items(), desc="localize"):
            camera = dataset.query_camera(query)
            log = localize_query(query, camera, retrieved, db3d, feature_file, match_file, conf, refiner)
            name = query.split("/")[-1]  # visuallocalization.net takes the basename, as localize_inloc writes
            T = log.pop("cam_from_world", None)
            if T is not None:
                poses[name] = T
            else:
                logger.warning("Query %s failed: %s (%d matches).", query, log["reason"], log["num_matches"])
                real = [r for r in retrieved if not r.startswith(VIRTUAL_PREFIX)]
                if conf["fallback_to_retrieved"] and real:
                    poses[name] = dataset.database_view(real[0]).cam_from_world
                    log["fallback"] = real[0]
            logs["loc"][query] = log
    db3d.close()
    write_poses(results, poses)
    provenance.write_record(results, rec)
    provenance.write_text(logs_path, json.dumps(logs, indent=1), rec)
    failed = sum(not v["success"] for v in logs["loc"].values())
    logger.info("Localized %d/%d queries; results in %s, logs in %s.",
                len(logs["loc"]) - failed, len(logs["loc"]), results, logs_path)
    return Path(results)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset_dir", type=Path, required=True)
    parser.add_argument("--retrieval", type=Path, required=True)
    parser.add_argument("--features", type=Path, required=True)
    parser.add_argument("--matches", type=Path, required=True)
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--skip_matches", type=int)
    parser.add_argument("--virtual_geometry", type=Path,
                        help="virtual-geometry.h5 of the virtual views in the pairs (VA)")
    parser.add_argument("--points3d", type=Path, help="database points file (default: points3d-<features stem>.h5 "
                        "beside the features, built where missing)")
    parser.add_argument("--refine_checkpoint", type=Path, help="RenderNet checkpoint: refine the poses (PR)")
    parser.add_argument("--hypotheses", choices=HYPOTHESES, default=confs["inloc"]["hypotheses"],
                        help="pooled: one RANSAC over all correspondences (localize_inloc's); per_view: also one per "
                        "retrieved view, the hypothesis most pooled correspondences agree with kept (the VA rows')")
    parser.add_argument("--fallback_to_retrieved", action="store_true",
                        help="write the top retrieved view's pose for failed queries (complete submissions)")
    parser.add_argument("--overwrite", action="store_true", help="replace results of ours made otherwise")
    args = parser.parse_args()
    dataset = InLocDataset(args.dataset_dir, cache_dir=args.results.parent)  # cutout poses cached beside the results
    refiner = None
    if args.refine_checkpoint is not None:
        refiner = PoseRefiner(dataset, args.features, args.refine_checkpoint)
    main(args.dataset_dir, args.retrieval, args.features, args.matches, args.results, args.skip_matches,
         conf={"fallback_to_retrieved": args.fallback_to_retrieved, "hypotheses": args.hypotheses}, dataset=dataset,
         virtual_geometry=args.virtual_geometry, refiner=refiner, overwrite=args.overwrite, points3d=args.points3d)
