"""Reader of the InLoc dataset layout (the real dataset and our generated copies of it).

Layout (names are paths relative to the dataset root, the keys of hloc's files)::

    database/cutouts/{FLOOR}/{SCAN}/{BUILDING}_cutout_{SCAN}_{yaw}_{pitch}.jpg   cutout image
    database/cutouts/{FLOOR}/{SCAN}/{...}.jpg.mat      XYZcut (H, W, 3) scan-frame 3D, NaN = none
    database/alignments/{FLOOR}/transformations/{BUILDING}_trans_{SCAN}.txt
                                                       lines 8..11: 4 x 4 P_after_GICP (scan -> world)
    query/iphone7/*.JPG                                queries (no ground truth)
    queries_with_intrinsics.txt                        optional: ``name MODEL w h params...``

Floors, scans, the number of cutouts and the image sizes are discovered from the files. A cutout's intrinsics
and pose are recovered from its XYZcut and cached in a JSON file (:mod:`.cutout_poses`).
"""

from __future__ import annotations

import os
import re
import weakref
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path
from typing import Iterable, NamedTuple, Optional

import cv2
import numpy as np
import scipy.io

from .. import logger
from ..geometry import camera_matrix, make_camera, pose_matrix
from ..io import FormatError, read_intrinsics
from .base import View
from .cutout_poses import (POSE_CACHE_FILE, POSE_METHOD_VERSION, DegenerateGeometryError, NoGeometryError, _PoseCache,
                           fit_camera)

CUTOUTS_DIR = "database/cutouts"
ALIGNMENTS_DIR = "database/alignments"
QUERY_DIR = "query/iphone7"
INTRINSICS_FILE = "queries_with_intrinsics.txt"
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")
CUTOUT_GLOB = "*/*/*_cutout_*"
CUTOUT_RE = re.compile(r"^(?P<building>.+?)_cutout_(?P<scan>.+)_(?P<yaw>-?\d+)_(?P<pitch>-?\d+)\.(?:jpe?g|png)$",
                       re.IGNORECASE)

IPHONE7_FOCAL = 4032.0 * 28.0 / 36.0  # hloc's assumption, for a 4032-pixel-wide image
IPHONE7_WIDTH = 4032.0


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
# Cutout poses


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
