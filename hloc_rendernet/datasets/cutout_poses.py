"""The camera and pose of an InLoc cutout recovered from its per-pixel 3D (XYZcut), and their cache.

A cutout is a perspective crop of a scan, so XYZcut[v, u] lies on the ray of pixel (u, v)
(hloc convention; (u + 0.5, v + 0.5) in COLMAP's): its intrinsics and pose are recovered
exactly from XYZcut (normalised DLT, RQ, nonlinear refinement: :func:`fit_camera`) and cached in a JSON file
(:class:`_PoseCache`), which :class:`~hloc_rendernet.datasets.inloc.InLocDataset` reads and fills.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import scipy.linalg
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..geometry import make_camera, pose_matrix
from ..io import FormatError

POSE_CACHE_FILE = "inloc-cutout-poses.json"

MIN_VALID_PIXELS = 100  # fewer valid XYZcut pixels: the cutout pose is not recovered
POSE_METHOD_VERSION = 1  # bump to invalidate cached poses when the recovery changes
_DLT_SAMPLES = 5000
_REFINE_SAMPLES = 3000
_SIMPLE_MAX_EFFECT_PX = 0.2  # fx, fy merged into one f when that moves no pixel by more


class DegenerateGeometryError(FormatError):
    """XYZcut does not determine the cutout's intrinsics (e.g. all points on one plane)."""


class NoGeometryError(FormatError):
    """XYZcut has too few valid pixels to recover the cutout's pose (a cutout facing empty space): such a
    cutout stays a database image for retrieval and matching, but has no pose and no 3D to offer."""


# ---------------------------------------------------------------------------------------------
# Camera recovery from per-pixel 3D


def valid_mask(xyz: np.ndarray) -> np.ndarray:
    """(H, W) bool: finite, non-zero XYZ (the scanner origin itself is never observed)."""
    return np.isfinite(xyz).all(-1) & (np.abs(xyz).sum(-1) > 0)


def _normalization(x: np.ndarray) -> np.ndarray:
    """Hartley normalisation (d+1 x d+1) of points (N, d): centred, mean distance sqrt(d)."""
    d = x.shape[1]
    c = x.mean(0)
    scale = np.sqrt(d) / max(np.linalg.norm(x - c, axis=1).mean(), 1e-12)
    T = np.eye(d + 1)
    T[:d, :d] *= scale
    T[:d, d] = -scale * c
    return T


def dlt_projection(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Normalised DLT: 3 x 4 P with x ~ P [X; 1], from 3D points X (N, 3) and 2D points x (N, 2)."""
    T2, T3 = _normalization(x), _normalization(X)
    xn = x @ T2[:2, :2].T + T2[:2, 2]
    Xh = np.concatenate([X @ T3[:3, :3].T + T3[:3, 3], np.ones((len(X), 1))], 1)
    A = np.zeros((2 * len(X), 12))
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -xn[:, :1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -xn[:, 1:] * Xh
    # Null vector from the 12 x 12 normal matrix: an SVD of the (2N x 12) A costs far more.
    Pn = np.linalg.eigh(A.T @ A)[1][:, 0].reshape(3, 4)
    return np.linalg.inv(T2) @ Pn @ T3


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K (3 x 3, positive diagonal, K[2, 2] = 1), R (3 x 3, det +1), t (3) with P ~ K [R | t]."""
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K, R = scipy.linalg.rq(P[:, :3])
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], R, t


def _unpack(params: np.ndarray, model: str, K_fixed: Optional[np.ndarray]):
    if model == "FIXED":
        K, rest = K_fixed, params
    elif model == "SIMPLE_PINHOLE":
        f, cx, cy = params[:3]
        K, rest = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]]), params[3:]
    else:
        fx, fy, cx, cy = params[:4]
        K, rest = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), params[4:]
    return K, Rotation.from_rotvec(rest[:3]).as_matrix(), rest[3:6]


def reprojection_residuals(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, 2) projections of X (N, 3) by K [R | t] minus x (N, 2), both in COLMAP's pixel convention."""
    Xc = R @ X.T + t[:, None]  # (3, N): much faster than X @ R.T for large N
    with np.errstate(divide="ignore", invalid="ignore"):
        p = Xc[:2] / Xc[2]
    return (p * np.diag(K)[:2, None] + K[:2, 2:]).T - x


def _refine(params0, model, X, x, K_fixed=None, robust=True):
    def fun(p):
        K, R, t = _unpack(p, model, K_fixed)
        r = reprojection_residuals(K, R, t, X, x)
        return np.nan_to_num(r, nan=1e6, posinf=1e6, neginf=-1e6).ravel()
    return least_squares(fun, params0, method="trf", loss="soft_l1" if robust else "linear", f_scale=1.0,
                         x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=100)


def _robust_refine(params0, model, X, x, K_fixed=None):
    """Robust refinement, then twice least squares on the inliers (error < max(1 px, 3 x median))."""
    res = _refine(params0, model, X, x, K_fixed, robust=True)
    for _ in range(2):
        K, R, t = _unpack(res.x, model, K_fixed)
        err = np.linalg.norm(np.nan_to_num(reprojection_residuals(K, R, t, X, x), nan=1e6), axis=1)
        if err.max() < 0.1:  # exact data (a generated cutout): no outlier to drop, nothing to gain
            break
        inliers = err < max(1.0, 3 * np.median(err))
        if inliers.sum() < max(MIN_VALID_PIXELS // 2, 6):
            break
        res = _refine(res.x, model, X[inliers], x[inliers], K_fixed, robust=False)
    return res


def fit_camera(xyz: np.ndarray, K_fixed: Optional[np.ndarray] = None, source: str = "XYZcut",
               seed: int = 0) -> tuple[dict, np.ndarray, dict]:
    """Camera and pose of a perspective image from its per-pixel 3D.

    xyz: (H, W, 3), xyz[v, u] on the ray of pixel (u, v) (hloc convention), NaN where missing.
    K_fixed: known intrinsics (3 x 3, COLMAP convention): only the pose is estimated.
    Returns (camera dict at W x H, cam_from_xyz-frame 4 x 4, reprojection statistics in pixels over
    all valid pixels: rmse, mean, median, outliers = fraction above 3 px, num_valid).
    Raises FormatError with too few valid pixels, DegenerateGeometryError when the points do not
    determine the intrinsics.
    """
    height, width = xyz.shape[:2]
    valid = valid_mask(xyz)
    num_valid = int(valid.sum())
    if num_valid < MIN_VALID_PIXELS:
        raise NoGeometryError(f"{source}: only {num_valid} valid pixels, at least {MIN_VALID_PIXELS} are needed "
                          "to recover the cutout pose")
    v, u = np.nonzero(valid)
    X_all = xyz[v, u]
    x_all = np.stack([u, v], -1) + 0.5  # COLMAP's convention
    rng = np.random.default_rng(seed)
    sample = rng.permutation(num_valid)[:_REFINE_SAMPLES]
    X, x = X_all[sample], x_all[sample]

    if K_fixed is None:
        n = min(_DLT_SAMPLES, len(X))
        try:
            K, R, t = decompose_projection(dlt_projection(X[:n], x[:n]))
        except (np.linalg.LinAlgError, ValueError) as e:
            raise DegenerateGeometryError(f"{source}: the DLT is degenerate ({e}; planar scene?)") from e
        in_front = np.mean((X @ R.T + t)[:, 2] > 0)
        if not np.isfinite(K).all() or in_front < 0.5:
            raise DegenerateGeometryError(f"{source}: the DLT found no camera in front of the points")
        res = _robust_refine(np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], Rotation.from_matrix(R).as_rotvec(), t],
                             "PINHOLE", X, x)
        _check_determined(res, width, height, source)
        fx, fy, cx, cy = res.x[:4]
        effect = 0.5 * abs(fx - fy) * max(cx, width - cx, cy, height - cy) / min(fx, fy)
        if effect < _SIMPLE_MAX_EFFECT_PX:
            res = _robust_refine(np.r_[(fx + fy) / 2, res.x[2:]], "SIMPLE_PINHOLE", X, x)
            model = "SIMPLE_PINHOLE"
        else:
            model = "PINHOLE"
    else:
        ok, rvec, tvec = cv2.solvePnP(X, x, K_fixed, None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise DegenerateGeometryError(f"{source}: PnP with known intrinsics failed")
        res = _robust_refine(np.r_[rvec.ravel(), tvec.ravel()], "FIXED", X, x, K_fixed)
        model = "FIXED"

    K, R, t = _unpack(res.x, model, K_fixed)
    if model == "FIXED":
        camera = make_camera(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    else:
        n_params = 3 if model == "SIMPLE_PINHOLE" else 4
        camera = {"model": model, "width": width, "height": height, "params": [float(p) for p in res.x[:n_params]]}
    err = np.linalg.norm(reprojection_residuals(K, R, t, X_all, x_all), axis=1)
    err = np.nan_to_num(err, nan=1e6, posinf=1e6)
    stats = {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()), "median": float(np.median(err)),
             "outliers": float(np.mean(err > 3.0)), "num_valid": num_valid}
    return camera, pose_matrix(R, t), stats


def _check_determined(res, width: int, height: int, source: str):
    """DegenerateGeometryError when the refined intrinsics are implausible or poorly determined."""
    fx, fy, cx, cy = res.x[:4]
    if not (fx > 0 and fy > 0 and 0.8 < fx / fy < 1.25 and 0 < cx < width and 0 < cy < height):
        raise DegenerateGeometryError(f"{source}: implausible intrinsics fx={fx:.4g} fy={fy:.4g} cx={cx:.4g} "
                                      f"cy={cy:.4g} for a {width} x {height} image")
    J = res.jac
    sigma = max(np.sqrt(2 * res.cost / max(len(res.jac), 1)), 0.5)  # at least half a pixel of noise
    try:
        cov = np.linalg.inv(J.T @ J) * sigma ** 2
        std = np.sqrt(np.abs(np.diag(cov))[:4])
    except np.linalg.LinAlgError:
        std = np.full(4, np.inf)
    rel = std / np.array([fx, fy, width, height])
    if not np.isfinite(rel).all() or rel.max() > 0.01:
        raise DegenerateGeometryError(f"{source}: the 3D points do not determine the intrinsics "
                                      f"(relative std of fx, fy, cx, cy: {np.round(rel, 4).tolist()}; "
                                      "nearly planar scene?)")


# ---------------------------------------------------------------------------------------------
# The cache


POSE_CACHE_STEP = "cutout_poses"  # the step name of the cache's provenance record


def pose_cache_record() -> dict:
    """The provenance record a pose cache holds (its ``provenance`` key: the file is our own JSON, and several
    processes merge into it, so the record lives inside it rather than in a sidecar with a content hash)."""
    from ..provenance import make_record
    return make_record(POSE_CACHE_STEP, {"method_version": POSE_METHOD_VERSION}, {})


class _PoseCache:
    """Recovered cutout poses of one dataset root in a JSON file (shared by roots), flushed in batches.

    The file carries a provenance record (:func:`pose_cache_record`): a file of that name without it (a user's, or
    one of an older version of this package) is refused (:class:`provenance.ProvenanceError`), never read or
    overwritten. Entries of another POSE_METHOD_VERSION are dropped and recomputed (a cache of ours)."""

    def __init__(self, path: Optional[Path], root: Path):
        self.path, self.root = (Path(path) if path else None), str(root)
        self.entries: dict[str, dict] = {}
        self.dirty = 0
        self.last_flush = time.time()
        self.read_mtime = None  # the file's mtime when its entries were last merged in
        self._merge_file()

    def _mtime(self) -> Optional[int]:
        try:
            return os.stat(self.path).st_mtime_ns if self.path is not None else None
        except OSError:
            return None

    def _merge_file(self):
        """Take in the file's entries of this root (another process or dataset object may have added some since);
        the entries not flushed yet keep theirs."""
        mtime = self._mtime()
        if mtime is not None and mtime != self.read_mtime:
            self.entries = {**self._read().get(self.root, {}), **self.entries}
            self.read_mtime = mtime

    def _read(self) -> dict:
        """The cache's datasets (of this method version), after checking the file is ours."""
        from ..provenance import ProvenanceError
        try:
            data = json.loads(self.path.read_text())
            record = data.get("provenance") if isinstance(data, dict) else None
            step = record.get("step") if isinstance(record, dict) else None
            why = "has no hloc_rendernet provenance record" if step is None else f"holds a record of {step}"
        except (OSError, ValueError) as e:
            step, why = None, f"is not a readable JSON file ({type(e).__name__}: {e})"
        if step != POSE_CACHE_STEP:
            raise ProvenanceError(f"cutout pose cache {self.path} exists but {why} (not written by this package's "
                                  "InLocDataset): it is never overwritten; move it away or use another --outputs "
                                  "(cache) folder")
        if data.get("version") != POSE_METHOD_VERSION or not isinstance(data.get("datasets"), dict):
            return {}  # ours, of another pose recovery: recomputed
        return data["datasets"]

    def get(self, name: str, mat_path: Path) -> Optional[dict]:
        if name not in self.entries:
            self._merge_file()
        entry = self.entries.get(name)
        if entry is None or entry.get("version") != POSE_METHOD_VERSION:
            return None
        try:
            stat = os.stat(mat_path)
        except OSError:
            return None
        if (entry.get("mat_size"), entry.get("mat_mtime_ns")) != (stat.st_size, stat.st_mtime_ns):
            return None
        return entry

    def put(self, name: str, entry: dict):
        self.entries[name] = entry
        self.dirty += 1
        if self.dirty >= 100 or time.time() - self.last_flush > 30:
            self.flush()

    def flush(self):
        """Write the new entries (merged with what other processes wrote meanwhile), atomically."""
        if self.path is None or not self.dirty:
            return
        datasets = self._read() if self.path.exists() else {}
        merged = dict(datasets.get(self.root, {}))
        merged.update(self.entries)
        datasets[self.root] = merged
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"version": POSE_METHOD_VERSION, "provenance": pose_cache_record(),
                                   "datasets": datasets}))
        os.replace(tmp, self.path)
        self.entries = merged
        self.dirty, self.last_flush, self.read_mtime = 0, time.time(), self._mtime()
