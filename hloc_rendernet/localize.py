"""Baseline localization: retrieval -> matches -> 2D-3D from per-pixel 3D -> PnP.

What hloc's ``localize_inloc`` does, for any dataset whose database views give per-pixel
3D (InLoc cutouts, ScanNet frames, our generated buildings): for each query, all retrieved
database images with at least ``skip_matches`` matches are pooled into one PnP problem
(pycolmap's LO-RANSAC + refinement). Per-pixel 3D is read only when a match needs it, so
memory does not grow with the database. Differences to localize_inloc, on purpose:
- 0.5 is added to keypoints before PnP (COLMAP's pixel convention; localize_inloc skips it);
- the query camera comes from the dataset (queries_with_intrinsics.txt or the iPhone 7 rule
  scaled to the image width), and the RANSAC threshold scales with the query width
  (48 px at 4032 px, as InLoc);
- logs are JSON, and a query without usable matches is logged as failed instead of crashing.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger
from .geometry import rotmat_to_qvec
from .io import FormatError, find_pair, open_h5, parse_retrieval, write_poses

confs = {
    "inloc": {
        "skip_matches": 10,  # drop a retrieved image with fewer matches (localize_inloc's skip_matches)
        "ransac_max_error_at_4032": 48.0,  # px at 4032 px width, scaled with the query width
        "min_correspondences": 6,
        "min_inliers": 6,  # fewer inliers than this: the query is a failure
        "ransac_seed": 0,
        "fallback_to_retrieved": False,  # write the top retrieved view's pose for failures
    },
}


def interpolate_xyz(xyz: np.ndarray, keypoints: np.ndarray):
    """Sample a per-pixel 3D map at sub-pixel keypoints.

    Bilinear first; where one of the four neighbours is NaN, the nearest pixel instead
    (localize_inloc's rule, which keeps the most points with depth).
    xyz: (H, W, 3), NaN where unknown. keypoints: (N, 2) in hloc's convention.
    Returns points (N, 3) and valid (N,) bool.
    """
    h, w = xyz.shape[:2]
    kp = np.asarray(keypoints, dtype=np.float64)
    x = np.clip(kp[:, 0], 0, w - 1)
    y = np.clip(kp[:, 1], 0, h - 1)
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2) if w > 1 else np.zeros(len(x), int)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2) if h > 1 else np.zeros(len(y), int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    wx, wy = (x - x0)[:, None], (y - y0)[:, None]
    bilinear = ((1 - wx) * (1 - wy) * xyz[y0, x0] + wx * (1 - wy) * xyz[y0, x1]
                + (1 - wx) * wy * xyz[y1, x0] + wx * wy * xyz[y1, x1])
    nearest = xyz[np.rint(y).astype(int), np.rint(x).astype(int)]
    points = np.where(np.isnan(bilinear).any(1, keepdims=True), nearest, bilinear)
    valid = ~np.isnan(points).any(1)
    return points, valid


def _pose_dict(T: np.ndarray) -> dict:
    return {"qvec": rotmat_to_qvec(T[:3, :3]).tolist(), "tvec": T[:3, 3].tolist()}


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, camera: dict, conf: dict):
    """PnP with pycolmap on hloc-convention 2D points (N, 2) and world points (N, 3).

    Returns (cam_from_world 4 x 4, inlier mask (N,)) or None when PnP fails.
    """
    if len(points2d) < conf["min_correspondences"]:
        return None
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = conf["ransac_max_error_at_4032"] * camera["width"] / 4032.0
    options.ransac.random_seed = conf["ransac_seed"]
    cam = pycolmap.Camera(model=camera["model"], width=camera["width"], height=camera["height"],
                          params=camera["params"])
    ret = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(points2d + 0.5, dtype=np.float64),
        np.ascontiguousarray(points3d, dtype=np.float64), cam, options)
    if ret is None or ret["num_inliers"] < conf["min_inliers"]:
        return None
    T = np.eye(4)
    T[:3] = ret["cam_from_world"].matrix()
    return T, np.asarray(ret["inlier_mask"], bool)


def correspondences_from_retrieved(query: str, retrieved: list[str], world_xyz, feature_file, match_file,
                                   skip_matches: int, query_keypoints: np.ndarray):
    """Pool 2D-3D correspondences of a query over its retrieved views.

    world_xyz: name -> per-pixel world 3D (H, W, 3) of a database view, read on demand. Returns (points2d (N,2), points3d (N,3),
    source index (N,), per-view log list).
    """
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
        if name not in feature_file:
            raise KeyError(f"retrieved image {name!r} is not in features file {feature_file.filename}")
        kp_db = feature_file[name]["keypoints"][()].astype(np.float64)
        xyz, valid = interpolate_xyz(world_xyz(name), kp_db[idx_db])
        entry.update(used=True, with_3d=int(valid.sum()))
        p2d.append(query_keypoints[idx_q[valid]])
        p3d.append(xyz[valid])
        source.append(np.full(int(valid.sum()), i))
    if not p2d:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, int), per_view
    return np.concatenate(p2d), np.concatenate(p3d), np.concatenate(source), per_view


def localize_query(query: str, camera: dict, retrieved: list[str], world_xyz, feature_file, match_file,
                   conf: dict) -> dict:
    """Localize one query; returns its log entry (with 'cam_from_world' 4 x 4 on success)."""
    start = time.perf_counter()
    if query not in feature_file:
        raise KeyError(f"query {query!r} is not in features file {feature_file.filename}")
    kpq = feature_file[query]["keypoints"][()].astype(np.float64)
    p2d, p3d, source, per_view = correspondences_from_retrieved(
        query, retrieved, world_xyz, feature_file, match_file, conf["skip_matches"], kpq)
    log = {"retrieved": per_view, "num_matches": int(sum(v["matches"] for v in per_view)),
           "num_correspondences": int(len(p2d)), "camera": camera}
    ret = estimate_pose(p2d, p3d, camera, conf)
    if ret is None:
        log.update(success=False, num_inliers=0,
                   reason="no usable matches" if len(p2d) < conf["min_correspondences"] else "PnP failed")
    else:
        T, inliers = ret
        per_source = np.bincount(source[inliers], minlength=len(retrieved))
        for i, v in enumerate(per_view):
            v["inliers"] = int(per_source[i])
        log.update(success=True, num_inliers=int(inliers.sum()), cam_from_world=T, **_pose_dict(T))
    log["time_s"] = time.perf_counter() - start
    return log


def main(dataset_dir: Path, retrieval: Path, features: Path, matches: Path, results: Path,
         skip_matches: int | None = None, conf: dict | None = None, dataset=None) -> Path:
    """Localize every query of a pairs file; writes ``results`` and ``{results}_logs.json``.

    dataset: anything with ``query_camera(name)``, ``world_xyz(name)`` (per-pixel world 3D of a
    database view) and ``database_view(name)``; an InLocDataset of ``dataset_dir`` by default.
    """
    conf = {**confs["inloc"], **(conf or {})}
    if skip_matches is not None:
        conf["skip_matches"] = skip_matches
    retrieval_dict = parse_retrieval(retrieval)
    if not retrieval_dict:
        raise FormatError(f"retrieval pairs file {retrieval} has no pairs")
    if dataset is None:
        from .datasets.inloc import InLocDataset
        dataset = InLocDataset(dataset_dir)
    poses, logs = {}, {"features": str(features), "matches": str(matches), "retrieval": str(retrieval),
                       "conf": conf, "loc": {}}
    with open_h5(features, what="features file") as feature_file, open_h5(matches, what="matches file") as match_file:
        for query, retrieved in tqdm(retrieval_dict.items(), desc="localize"):
            camera = dataset.query_camera(query)
            log = localize_query(query, camera, retrieved, dataset.world_xyz, feature_file, match_file, conf)
            name = query.split("/")[-1]  # visuallocalization.net takes the basename, as localize_inloc writes
            T = log.pop("cam_from_world", None)
            if T is not None:
                poses[name] = T
            else:
                logger.warning("Query %s failed: %s (%d matches).", query, log["reason"], log["num_matches"])
                if conf["fallback_to_retrieved"] and retrieved:
                    poses[name] = dataset.database_view(retrieved[0]).cam_from_world
                    log["fallback"] = retrieved[0]
            logs["loc"][query] = log
    write_poses(results, poses)
    logs_path = Path(f"{results}_logs.json")
    logs_path.write_text(json.dumps(logs, indent=1))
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
    parser.add_argument("--fallback_to_retrieved", action="store_true",
                        help="write the top retrieved view's pose for failed queries (complete submissions)")
    args = parser.parse_args()
    main(args.dataset_dir, args.retrieval, args.features, args.matches, args.results, args.skip_matches,
         conf={"fallback_to_retrieved": args.fallback_to_retrieved})
