"""Reader of the InLoc dataset layout (the real dataset and our generated copies of it).

Layout (names are paths relative to the dataset root, the keys of hloc's files)::

    database/cutouts/{FLOOR}/{SCAN}/{BUILDING}_cutout_{SCAN}_{yaw}_{pitch}.jpg   cutout image
    database/cutouts/{FLOOR}/{SCAN}/{...}.jpg.mat      XYZcut (H, W, 3) scan-frame 3D, NaN = none
    database/alignments/{FLOOR}/transformations/{BUILDING}_trans_{SCAN}.txt
                                                       lines 8..11: 4 x 4 P_after_GICP (scan -> world)
    query/iphone7/*.JPG                                queries (no ground truth)
    queries_with_intrinsics.txt                        optional: ``name MODEL w h params...``

Floors, scans, the number of cutouts and the image sizes are discovered from the files.

A cutout is a perspective crop of a scan, so XYZcut[v, u] lies on the ray of pixel (u, v)
(hloc convention; (u + 0.5, v + 0.5) in COLMAP's): its intrinsics and pose are recovered
exactly from XYZcut (normalised DLT, RQ, nonlinear refinement) and cached in a JSON file.
"""

from __future__ import annotations

import json
import os
import re
import time
import weakref
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path
from typing import Iterable, NamedTuple, Optional

import cv2
import numpy as np
import scipy.io
import scipy.linalg
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .. import logger
from ..geometry import camera_matrix, make_camera, pose_matrix
from ..io import FormatError, read_intrinsics
from .base import View

CUTOUTS_DIR = "database/cutouts"
ALIGNMENTS_DIR = "database/alignments"
QUERY_DIR = "query/iphone7"
INTRINSICS_FILE = "queries_with_intrinsics.txt"
POSE_CACHE_FILE = "inloc-cutout-poses.json"
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")
CUTOUT_GLOB = "*/*/*_cutout_*"
CUTOUT_RE = re.compile(r"^(?P<building>.+?)_cutout_(?P<scan>.+)_(?P<yaw>-?\d+)_(?P<pitch>-?\d+)\.(?:jpe?g|png)$",
                       re.IGNORECASE)

IPHONE7_FOCAL = 4032.0 * 28.0 / 36.0  # hloc's assumption, for a 4032-pixel-wide image
IPHONE7_WIDTH = 4032.0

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


class CutoutName(NamedTuple):
    """The parts of a cutout name ``database/cutouts/FLOOR/SCAN/BUILDING_cutout_SCAN_yaw_pitch.jpg``."""
    floor: str
    scan: str
    building: str
    yaw: int
    pitch: int


def parse_cutout_name(name: str) -> CutoutName:
    """Split a cutout name (relative to the dataset root) into floor, scan, building, yaw, pitch."""
    parts = Path(name).parts
    match = CUTOUT_RE.match(parts[-1]) if len(parts) >= 3 else None
    if match is None:
        raise ValueError(f"{name!r} is not an InLoc cutout name "
                         f"(expected {CUTOUTS_DIR}/FLOOR/SCAN/BUILDING_cutout_SCAN_yaw_pitch.jpg)")
    return CutoutName(parts[-3], parts[-2], match["building"], int(match["yaw"]), int(match["pitch"]))


def view_floor(name: str) -> Optional[str]:
    """The floor of a cutout or virtual view name (``.../FLOOR/SCAN/file``), None if it has no such parts (the
    floor of a query, whose name has none, is :func:`hloc_rendernet.evaluate.floor_of`'s pattern)."""
    parts = Path(name).parts
    return parts[-3] if len(parts) >= 3 else None


# ---------------------------------------------------------------------------------------------
# Images


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image from its header, after EXIF orientation (as cv2.imread, hloc).

    Uses PIL (header only, a few microseconds for a 12 MP JPEG) and falls back to cv2.imread.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - PIL ships with scikit-image, a dependency
        Image = None
    if Image is not None:
        try:
            with Image.open(path) as im:
                width, height = im.size
                orientation = im.getexif().get(0x0112, 1) if im.format in ("JPEG", "MPO", "TIFF", "WEBP") else 1
            if orientation in (5, 6, 7, 8):  # transposed: cv2 rotates these on read
                width, height = height, width
            return int(width), int(height)
        except Exception as e:  # noqa: BLE001 - PIL raises many types; cv2 gets the last word
            logger.debug("PIL could not read the header of %s (%s); trying cv2.", path, e)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FormatError(f"{path}: not a readable image (truncated or corrupt?)")
    return int(image.shape[1]), int(image.shape[0])


def iphone7_camera(width: int, height: int) -> dict:
    """hloc's InLoc query camera: focal 4032 * 28 / 36 scaled to the width, centred principal point."""
    return make_camera(width, height, IPHONE7_FOCAL * width / IPHONE7_WIDTH, cx=width / 2, cy=height / 2)


# ---------------------------------------------------------------------------------------------
# Files


def read_xyzcut(mat_path: Path, image_path: Optional[Path] = None) -> np.ndarray:
    """XYZcut (H, W, 3) float64 of a cutout's .mat, NaN where missing, in the scan frame.

    image_path: the cutout image, whose size XYZcut must match (checked when given).
    Reads MATLAB v4-v7 files with scipy and v7.3 (HDF5) files with h5py.
    """
    mat_path = Path(mat_path)
    if not mat_path.is_file():
        raise FileNotFoundError(f"cutout 3D file not found: {mat_path}")
    try:
        data = scipy.io.loadmat(str(mat_path), variable_names=["XYZcut"])
    except NotImplementedError:  # MATLAB v7.3 is HDF5
        data = _read_mat73(mat_path)
    except Exception as e:  # noqa: BLE001 - scipy raises ValueError, TypeError, OSError, zlib errors...
        raise FormatError(f"{mat_path}: not a readable MATLAB file (truncated or corrupt?): "
                          f"{type(e).__name__}: {e}") from e
    if "XYZcut" not in data:
        try:
            variables = [v[0] for v in scipy.io.whosmat(str(mat_path))]
        except Exception:  # noqa: BLE001
            variables = sorted(k for k in data if not k.startswith("__"))
        raise FormatError(f"{mat_path}: no variable 'XYZcut' (has {variables})")
    xyz = np.asarray(data["XYZcut"])
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise FormatError(f"{mat_path}: XYZcut has shape {xyz.shape}, expected (H, W, 3)")
    if not np.issubdtype(xyz.dtype, np.number):
        raise FormatError(f"{mat_path}: XYZcut has non-numeric type {xyz.dtype}")
    if image_path is not None:
        width, height = image_size(image_path)
        if xyz.shape[:2] != (height, width):
            raise FormatError(f"{mat_path}: XYZcut is {xyz.shape[1]} x {xyz.shape[0]} (W x H) but the image "
                              f"{image_path} is {width} x {height}")
    return xyz.astype(np.float64, copy=False)


def _read_mat73(mat_path: Path) -> dict:
    import h5py
    try:
        with h5py.File(str(mat_path), "r") as fd:
            if "XYZcut" not in fd:
                raise FormatError(f"{mat_path}: no variable 'XYZcut' (has {sorted(fd.keys())})")
            return {"XYZcut": fd["XYZcut"][()].T}  # MATLAB is column-major: HDF5 holds (3, W, H)
    except OSError as e:
        raise FormatError(f"{mat_path}: not a readable MATLAB v7.3 file (truncated or corrupt?): {e}") from e


def read_alignment(path: Path) -> np.ndarray:
    """P_after_GICP (4 x 4, scan -> world) from lines 8..11 of an InLoc transformation file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"scan alignment file not found: {path}")
    lines = path.read_text(errors="replace").splitlines()
    if len(lines) < 11:
        raise FormatError(f"{path}: {len(lines)} lines, expected at least 11 "
                          "(P_after_GICP is on lines 8..11)")
    rows = []
    for i in range(7, 11):
        fields = lines[i].replace(",", " ").split()
        try:
            row = [float(x) for x in fields]
        except ValueError as e:
            raise FormatError(f"{path}:{i + 1}: non-numeric P_after_GICP row {lines[i]!r}") from e
        if len(row) != 4:
            raise FormatError(f"{path}:{i + 1}: P_after_GICP row has {len(row)} values, expected 4 "
                              f"(a 4 x 4 matrix on lines 8..11): {lines[i]!r}")
        rows.append(row)
    P = np.array(rows)
    if not np.isfinite(P).all():
        raise FormatError(f"{path}: P_after_GICP has non-finite values")
    if not np.allclose(P[3], [0, 0, 0, 1], atol=1e-6):
        raise FormatError(f"{path}: P_after_GICP last row is {P[3].tolist()}, expected [0, 0, 0, 1]")
    _similarity_parts(P, path)  # validates
    return P


def _similarity_parts(P: np.ndarray, path) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R (3 x 3), translation t (3) of P = [s R | t]; FormatError otherwise."""
    A = P[:3, :3]
    det = np.linalg.det(A)
    if det <= 0:
        raise FormatError(f"{path}: P_after_GICP is not a rigid transform (determinant {det:.3g})")
    s = det ** (1 / 3)
    U, _, Vt = np.linalg.svd(A / s)
    R = U @ Vt
    if np.abs(A / s - R).max() > 1e-3:
        raise FormatError(f"{path}: P_after_GICP is not a rigid (or similarity) transform")
    return s, R, P[:3, 3]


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


def _recover_entry(name: str, image_path: str, mat_path: str) -> dict:
    """Cache entry of one cutout, computed from its files (a module function: runs in workers)."""
    xyz = read_xyzcut(Path(mat_path), Path(image_path))
    stat = os.stat(mat_path)
    entry = {"mat_size": stat.st_size, "mat_mtime_ns": stat.st_mtime_ns, "version": POSE_METHOD_VERSION}
    try:
        camera, cam_from_scan, stats = fit_camera(xyz, source=mat_path)
    except DegenerateGeometryError as e:
        entry["degenerate"] = str(e)
        return entry
    except NoGeometryError as e:
        entry["unposed"] = str(e)
        return entry
    entry.update(camera=camera, cam_from_scan=cam_from_scan.tolist(), **stats, method="dlt")
    return entry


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


# ---------------------------------------------------------------------------------------------
# The dataset


class InLocDataset:
    """An InLoc-layout dataset.

    root: the dataset root (holding database/ and query/).
    cache_dir: where the recovered cutout poses are cached (``inloc-cutout-poses.json``);
        None: recovered again in every process.
    """

    def __init__(self, root: Path, cache_dir: Optional[Path] = None, query_dir: str = QUERY_DIR):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"InLoc dataset root not found: {self.root}")
        self.query_dir = query_dir
        self._db_names: Optional[list[str]] = None
        self._alignments: dict[tuple[str, str, str], np.ndarray] = {}
        self._query_intrinsics: Optional[dict[str, dict]] = None
        cache_path = Path(cache_dir) / POSE_CACHE_FILE if cache_dir is not None else None
        self._cache = _PoseCache(cache_path, self.root.resolve())
        weakref.finalize(self, self._cache.flush)

    # -- names ---------------------------------------------------------------------------------

    def database_names(self, floors: Optional[Iterable[str]] = None) -> list[str]:
        """Sorted cutout names (relative to the root), optionally of some floors only."""
        if self._db_names is None:
            self._db_names = self._discover_cutouts()
        if floors is None:
            return list(self._db_names)
        floors = [floors] if isinstance(floors, str) else list(floors)
        unknown = set(floors) - set(self.floors())
        if unknown:
            raise ValueError(f"unknown floors {sorted(unknown)} in {self.root} (has {self.floors()})")
        return [n for n in self._db_names if Path(n).parts[-3] in floors]

    def floors(self) -> list[str]:
        """Sorted floor names (the folders under database/cutouts that hold cutouts)."""
        return sorted({Path(n).parts[-3] for n in self.database_names()})

    def scans(self, floor: Optional[str] = None) -> list[tuple[str, str]]:
        """Sorted (floor, scan) pairs."""
        return sorted({(p.floor, p.scan) for p in map(parse_cutout_name, self.database_names(floor))})

    def _discover_cutouts(self) -> list[str]:
        base = self.root / CUTOUTS_DIR
        pattern = base / CUTOUT_GLOB
        paths = [p for p in base.glob(CUTOUT_GLOB) if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()]
        names, skipped = [], []
        for p in paths:
            (names if CUTOUT_RE.match(p.name) else skipped).append(p.relative_to(self.root).as_posix())
        if skipped:
            logger.warning("Skipping %d files in %s that are not named BUILDING_cutout_SCAN_yaw_pitch "
                           "(e.g. %s).", len(skipped), base, skipped[0])
        if not names:
            raise FileNotFoundError(f"no InLoc cutouts found: glob {pattern} matched no "
                                    f"BUILDING_cutout_SCAN_yaw_pitch{{{','.join(IMAGE_EXTENSIONS)}}} image")
        return sorted(names)

    def query_names(self) -> list[str]:
        """Sorted query image names (relative to the root) in query/iphone7, any image extension."""
        qdir = self.root / self.query_dir
        if not qdir.is_dir():
            raise FileNotFoundError(f"InLoc query folder not found: {qdir}")
        names = sorted(p.relative_to(self.root).as_posix() for p in qdir.iterdir()
                       if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not names:
            raise FileNotFoundError(f"no query images ({'/'.join(IMAGE_EXTENSIONS)}, any case) in {qdir}")
        return names

    # -- paths ---------------------------------------------------------------------------------

    def image_path(self, name: str) -> Path:
        return self.root / name

    def mat_path(self, name: str) -> Path:
        """The cutout's XYZcut file: the image path + '.mat'."""
        return self.root / (name + ".mat")

    def alignment_path(self, name: str) -> Path:
        """database/alignments/FLOOR/transformations/BUILDING_trans_SCAN.txt of a cutout."""
        p = parse_cutout_name(name)
        return self.root / ALIGNMENTS_DIR / p.floor / "transformations" / f"{p.building}_trans_{p.scan}.txt"

    # -- geometry ------------------------------------------------------------------------------

    def scan_alignment(self, name: str) -> np.ndarray:
        """P_after_GICP (4 x 4, scan -> world) of the cutout's scan (cached per scan)."""
        p = parse_cutout_name(name)
        key = (p.floor, p.building, p.scan)
        if key not in self._alignments:
            self._alignments[key] = read_alignment(self.alignment_path(name))
        return self._alignments[key]

    def load_xyzcut(self, name: str) -> np.ndarray:
        """XYZcut (H, W, 3) float64 in the scan frame, NaN where missing (read from disk each call)."""
        image = self.image_path(name)
        if not image.is_file():
            raise FileNotFoundError(f"cutout image not found: {image}")
        return read_xyzcut(self.mat_path(name), image)

    def world_xyz(self, name: str) -> np.ndarray:
        """Per-pixel world coordinates (H, W, 3), NaN where missing: P_after_GICP applied to XYZcut."""
        P = self.scan_alignment(name)
        xyz = self.load_xyzcut(name)
        return xyz @ P[:3, :3].T + P[:3, 3]

    def cutout_pose(self, name: str) -> tuple[dict, np.ndarray, float]:
        """(camera, cam_from_world 4 x 4, reprojection RMSE in pixels) of a cutout, from its XYZcut."""
        P = self.scan_alignment(name)  # fail early on a bad alignment, before the 3D is read
        entry = self._entry(name)
        s, R_P, t_P = _similarity_parts(P, self.alignment_path(name))
        T = np.asarray(entry["cam_from_scan"])
        R = T[:3, :3] @ R_P.T  # x ~ K (R_s X_s + t_s), X_s = R_P^T (X_w - t_P) / s
        return dict(entry["camera"]), pose_matrix(R, s * T[:3, 3] - R @ t_P), float(entry["rmse"])

    def _entry(self, name: str, allow_shared: bool = True) -> dict:
        image, mat = self.image_path(name), self.mat_path(name)
        entry = self._cache.get(name, mat)
        if entry is None:
            if not image.is_file():
                raise FileNotFoundError(f"cutout image not found: {image}")
            entry = _recover_entry(name, str(image), str(mat))
            self._store(name, entry)
        if "unposed" in entry:
            raise NoGeometryError(entry["unposed"])
        if "degenerate" in entry:
            if not allow_shared:
                raise DegenerateGeometryError(entry["degenerate"])
            entry = self._recover_shared(name, entry)
        return entry

    def _store(self, name: str, entry: dict):
        if "rmse" in entry:
            level = logger.warning if entry["rmse"] > 1.0 else logger.debug
            level("Cutout %s: camera %s recovered from XYZcut with a reprojection RMSE of %.3f px%s "
                  "(mean %.3f, median %.3f px, %.2f%% of %d pixels above 3 px).", name, entry["camera"]["model"],
                  entry["rmse"], " > 1 px" if entry["rmse"] > 1.0 else "", entry["mean"], entry["median"],
                  100 * entry["outliers"], entry["num_valid"])
        self._cache.put(name, entry)

    def _recover_shared(self, name: str, degenerate: dict) -> dict:
        """Pose of a cutout whose XYZcut does not fix K, with the intrinsics of a sibling of its scan."""
        p = parse_cutout_name(name)
        width, height = image_size(self.image_path(name))
        siblings = [n for n in self.database_names([p.floor]) if n != name
                    and parse_cutout_name(n)[:3] == p[:3]]
        for other in siblings:
            try:
                ref = self._entry(other, allow_shared=False)
            except (DegenerateGeometryError, NoGeometryError):
                continue
            cam = ref["camera"]
            if (cam["width"], cam["height"]) != (width, height):
                continue
            xyz = self.load_xyzcut(name)
            camera, cam_from_scan, stats = fit_camera(xyz, K_fixed=camera_matrix(cam),
                                                      source=str(self.mat_path(name)))
            logger.info("Cutout %s: %s; used the intrinsics of %s (RMSE %.3f px).",
                        name, degenerate["degenerate"], other, stats["rmse"])
            entry = {k: degenerate[k] for k in ("mat_size", "mat_mtime_ns", "version")}
            entry.update(camera=camera, cam_from_scan=cam_from_scan.tolist(), **stats,
                         method=f"intrinsics of {other}")
            self._store(name, entry)
            return entry
        raise DegenerateGeometryError(f"{degenerate['degenerate']}; and no other cutout of scan {p.floor}/{p.scan} "
                                      "of the same size gives intrinsics to borrow")

    def precompute_poses(self, names: Optional[Iterable[str]] = None, num_workers: int = 1) -> None:
        """Recover (and cache) the poses of many cutouts, in num_workers processes."""
        names = self.database_names() if names is None else list(names)
        todo = [n for n in names if self._cache.get(n, self.mat_path(n)) is None]
        if not todo:
            return
        logger.info("Recovering the cameras of %d cutouts from their XYZcut (%d cached).",
                    len(todo), len(names) - len(todo))
        args = [(n, str(self.image_path(n)), str(self.mat_path(n))) for n in todo]
        if num_workers > 1 and len(todo) > 1:
            with ProcessPoolExecutor(num_workers) as pool:
                for (n, *_), entry in zip(args, pool.map(_recover_entry, *zip(*args), chunksize=4)):
                    self._store(n, entry)
        else:
            for i, a in enumerate(args):
                self._store(a[0], _recover_entry(*a))
                if (i + 1) % 100 == 0:
                    logger.info("%d / %d cutouts.", i + 1, len(args))
        for n in todo:
            try:
                self._entry(n)  # degenerate ones: borrow intrinsics
            except NoGeometryError:
                pass  # no pose: posed_database_names leaves it out
        self._cache.flush()

    def posed_database_names(self, floors: Optional[Iterable[str]] = None) -> list[str]:
        """The cutouts of :meth:`database_names` whose pose can be recovered (not those whose XYZcut is
        nearly empty): the ones that can be rendered from, trained on or sampled around."""
        names = self.database_names(floors)
        self.precompute_poses(names)
        posed = [n for n in names if "unposed" not in self._cache.get(n, self.mat_path(n))]
        if len(posed) < len(names) and not getattr(self, "_unposed_warned", False):
            logger.warning("%d of %d cutouts in %s have too few 3D points for a pose (e.g. %s): left out of "
                           "rendering, training and virtual-view sampling.", len(names) - len(posed), len(names),
                           self.root, next(n for n in names if n not in set(posed)))
            self._unposed_warned = True
        return posed

    def save_pose_cache(self):
        """Write the recovered poses now (also done in batches and when the dataset is released)."""
        self._cache.flush()

    # -- views ---------------------------------------------------------------------------------

    def database_view(self, name: str) -> View:
        """Cutout view: recovered camera and world pose, world XYZ read on demand."""
        camera, cam_from_world, _ = self.cutout_pose(name)
        return View(name, self.image_path(name), camera, cam_from_world, partial(self.world_xyz, name))

    def database_views(self, floors: Optional[Iterable[str]] = None, names: Optional[Iterable[str]] = None,
                       num_workers: int = 1) -> list[View]:
        """Views of all cutouts (or of some floors, or of the given names)."""
        names = self.database_names(floors) if names is None else list(names)
        self.precompute_poses(names, num_workers)
        return [self.database_view(n) for n in names]

    def query_camera(self, name: str) -> dict:
        """From queries_with_intrinsics.txt where it lists the query, else hloc's iPhone 7 rule."""
        if self._query_intrinsics is None:
            path = self.root / INTRINSICS_FILE
            self._query_intrinsics = read_intrinsics(path) if path.exists() else {}
        image = self.image_path(name)
        width, height = image_size(image)
        camera = self._query_intrinsics.get(name)
        if camera is None:
            if self._query_intrinsics:
                logger.warning("Query %s is not in %s: using hloc's iPhone 7 intrinsics.",
                               name, self.root / INTRINSICS_FILE)
            return iphone7_camera(width, height)
        if (camera["width"], camera["height"]) != (width, height):
            raise FormatError(f"{self.root / INTRINSICS_FILE}: {name} is {camera['width']} x {camera['height']} "
                              f"there but the image {image} is {width} x {height}")
        return dict(camera)

    def query_view(self, name: str) -> View:
        """Query view: camera, no pose (InLoc has no public ground truth), no 3D."""
        return View(name, self.image_path(name), self.query_camera(name), None, None)

    def query_views(self) -> list[View]:
        return [self.query_view(n) for n in self.query_names()]
