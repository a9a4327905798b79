"""World 3D points of the database keypoints, computed once per database and stored beside features.h5.

    python -m hloc_rendernet.db_points --dataset DIR --features feats.h5 [--output FILE] [--names FILE]

Localization needs, for each matched database keypoint, its world point: the real view's per-pixel world 3D
(InLoc's XYZcut under P_after_GICP, 46 MB per 1600 x 1200 cutout) sampled at the keypoint
(:func:`interpolate_xyz`). Reading that map once per (query, retrieved view) pair reads each cutout's map
dozens of times; this step reads it once per database, samples every keypoint of the view, and writes

- ``points3d-<features stem>.h5`` (:func:`hloc_rendernet.filenames.points3d`) beside the features file (a name
  that globs for ``feats-*.h5`` do not pick up): one group per database
  image name with ``points3d`` (N, 3) float64, the world point of keypoint i of that name's group in
  features.h5, NaN (the whole row) where the map has no 3D there. float64 because the map is float64 and
  :func:`interpolate_xyz` computes in float64: the stored points are the very values the pairwise read gave,
  so the PnP inputs, and the poses, are bit-identical. Group attribute ``keypoints_sha1``: the fingerprint
  (:func:`fingerprint`) of the keypoints it was sampled at; file attributes ``features`` (the features file it
  was first built from) and ``dataset`` (the dataset root, where known).

A group whose fingerprint differs from its view's keypoints in the features file is stale: :func:`main`
rebuilds it (with a warning naming both files); :class:`DatabasePoints` (the reader) refuses it. A points file
of another dataset root is rebuilt whole. The per-pixel 3D itself is trusted not to change under the same
dataset root (regenerate the dataset elsewhere, or delete the points file). Memory: one view's map at a time.
Virtual views are not stored here: their points are in ``virtual-geometry.h5`` already.
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from tqdm import tqdm

from . import filenames, logger, provenance
from .io import FormatError, atomic_h5, open_h5, require_file, write_group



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


def fingerprint(keypoints: np.ndarray) -> str:
    """sha1 of the keypoints (N, 2) as float64 (the exact values any stored dtype widens to) and their shape."""
    kp = np.ascontiguousarray(keypoints, dtype=np.float64)
    return hashlib.sha1(repr(kp.shape).encode() + kp.tobytes()).hexdigest()


def view_points(xyz: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """(N, 3) float64: :func:`interpolate_xyz` of every keypoint (N, 2) on the map (H, W, 3), NaN rows where
    invalid. Row i equals what interpolate_xyz gives for keypoint i alone (its rule is per keypoint)."""
    points, valid = interpolate_xyz(xyz, keypoints)
    points = np.array(points, dtype=np.float64)
    points[~valid] = np.nan
    return points


def _keypoints(feature_file, name: str) -> np.ndarray:
    if name not in feature_file or "keypoints" not in feature_file[name]:
        raise KeyError(f"database image {name!r} has no keypoints in features file {feature_file.filename}")
    return feature_file[name]["keypoints"][()]


def main(features: Path, world_xyz: Callable[[str], np.ndarray], names: Iterable[str], output: Path | None = None,
         dataset_root: Path | None = None) -> Path:
    """Write the world points of the keypoints of ``names`` (real database views) into ``output``
    (:func:`hloc_rendernet.filenames.points3d` of features by default), skipping those already there with the same
    keypoints.

    world_xyz: name -> (H, W, 3) per-pixel world 3D (read one view at a time); dataset_root: recorded, and a
    file of another root rebuilt. Returns the points file.
    """
    features = Path(features)
    output = filenames.points3d(features) if output is None else Path(output)
    require_file(features, "features file")
    names = list(dict.fromkeys(names))
    root = None if dataset_root is None else str(Path(dataset_root).resolve())  # the same root however spelt
    # Its provenance record names the dataset only: each view's freshness is its keypoints' fingerprint (the
    # features file grows, and build_virtual_db adds to copies of it, without changing the real views' keypoints).
    rec = provenance.make_record("db_points", {"rule": "db_points.view_points"}, {"dataset": root})
    if output.exists() and not provenance.same(provenance.check_owned(output, "db_points", "database points file"),
                                               rec):  # ours (a file not ours is refused above), of another dataset
        logger.warning("Database points file %s was built for another dataset than %s: rebuilding it.", output, root)
        provenance.prepare(output, rec, overwrite=True, what="database points file")
    todo = []
    with open_h5(features, what="features file") as ff:
        stored = {}
        if output.exists():
            with open_h5(output, what="database points file") as fd:
                stored = {n: fd[n].attrs.get("keypoints_sha1") for n in names if n in fd and "points3d" in fd[n]}
        for name in names:
            sha = fingerprint(_keypoints(ff, name))
            if stored.get(name) == sha:
                continue
            if name in stored:
                logger.warning("Database points of %s in %s were built from other keypoints than those in %s: "
                               "rebuilding them.", name, output, features)
            todo.append((name, sha))
        if todo:
            with atomic_h5(output, rec, "database points file") as out:  # crash-safe: see io.atomic_h5
                out.fd.attrs["features"] = str(features)
                if root is not None:
                    out.fd.attrs["dataset"] = root
                for name, sha in tqdm(todo, desc="database 3D points"):
                    kp = _keypoints(ff, name)
                    write_group(out.fd, name, {"points3d": view_points(world_xyz(name), kp)},
                                attrs={"keypoints_sha1": sha})
                    out.tick()
    if todo:
        logger.info("World points of %d database views written to %s (%d already there).", len(todo), output,
                    len(names) - len(todo))
    return output


class DatabasePoints:
    """Reader of a points file (kept open; :meth:`close`): the world points of a real view's keypoints.

    A view that is missing, or whose keypoints are not the ones its points were sampled at, raises (build it
    with :func:`main`); nothing falls back to the per-pixel 3D.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.fd = open_h5(self.path, what="database points file")
        self.datasets: dict = {}  # name -> its checked points3d dataset (HDF5 path lookups cost ms on a loaded core)

    def points(self, name: str, keypoints: np.ndarray, idx: np.ndarray, features: str = "the features file"):
        """(points (n, 3) float64, valid (n,)) of the keypoints idx (n,) of view name; keypoints (N, 2): all
        keypoints of its group in ``features`` (checked against the fingerprint once per name)."""
        dset = self.datasets.get(name)
        if dset is None:
            dset = self.fd.get(f"{name}/points3d")
            if dset is None:
                raise KeyError(f"database view {name!r} is not in database points file {self.path} (built from "
                               f"{self.fd.attrs.get('features')}); build it with hloc_rendernet.db_points for "
                               f"{features}")
            if dset.parent.attrs.get("keypoints_sha1") != fingerprint(keypoints):
                raise FormatError(f"database points of {name!r} in {self.path} were built from other keypoints "
                                  f"than those in {features} (built from {self.fd.attrs.get('features')}): rebuild "
                                  f"them with hloc_rendernet.db_points, or delete {self.path}")
            self.datasets[name] = dset
        pts = dset[()][idx]
        return pts, ~np.isnan(pts).any(1)

    def close(self):
        self.fd.close()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="InLoc-layout dataset root")
    parser.add_argument("--features", type=Path, required=True, help="features.h5 holding the database views")
    parser.add_argument("--output", type=Path, help="default: points3d-<features stem>.h5 beside the features")
    parser.add_argument("--names", type=Path, help="text file of database names (default: every cutout)")
    args = parser.parse_args()
    from .datasets.inloc import InLocDataset
    dataset = InLocDataset(args.dataset)
    db_names = args.names.read_text().split() if args.names else dataset.database_names()
    main(args.features, dataset.world_xyz, db_names, args.output, dataset_root=dataset.root)
