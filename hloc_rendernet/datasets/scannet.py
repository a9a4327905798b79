"""Reader of ScanNet exports (the output of ScanNet's SensReader).

Layout of a scene folder ``sceneXXXX_YY``::

    color/{i}.jpg                      colour frames
    depth/{i}.png                      16-bit depth in millimetres, 0 = missing
    pose/{i}.txt                       4 x 4 camera-to-world (-inf / NaN where tracking failed)
    intrinsic/intrinsic_color.txt      4 x 4, K of the colour camera in its top-left 3 x 3
    intrinsic/intrinsic_depth.txt      4 x 4, K of the depth camera

ScanNet's K maps camera points to pixel *indices* (the centre of the top-left pixel is (0, 0),
OpenCV's and hloc's 2D convention), so the COLMAP camera dict gets ``cx + 0.5, cy + 0.5``
(``principal_point="colmap"`` takes K as COLMAP's instead).
View names are ``sceneXXXX_YY/color/{i}.jpg``, relative to the folder that holds the scene.
"""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .. import logger
from ..geometry import camera_matrix, invert_pose, make_camera, transform_points
from ..io import FormatError
from .base import View
from .inloc import image_size


def read_matrix4(path: Path, what: str = "4 x 4 matrix file") -> np.ndarray:
    """A 4 x 4 matrix written as 4 lines of 4 numbers (inf / nan allowed)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    rows = [line.replace(",", " ").split() for line in path.read_text(errors="replace").splitlines()]
    rows = [r for r in rows if r]
    if len(rows) != 4 or any(len(r) != 4 for r in rows):
        raise FormatError(f"{path}: expected a 4 x 4 matrix (4 lines of 4 numbers), got lines of "
                          f"{[len(r) for r in rows]} values")
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError as e:
        raise FormatError(f"{path}: non-numeric value in a 4 x 4 matrix: {e}") from e


def _intrinsics(path: Path) -> np.ndarray:
    """K (3 x 3) from a ScanNet intrinsic file, checked."""
    M = read_matrix4(path, "ScanNet intrinsic file")
    K = M[:3, :3]
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) \
            or abs(K[1, 0]) > 1e-9:
        raise FormatError(f"{path}: not a pinhole intrinsic matrix: {K.tolist()}")
    if abs(K[0, 1]) > 1e-6 * K[0, 0]:
        raise FormatError(f"{path}: non-zero skew {K[0, 1]} is not supported")
    return K


def _frame_ids(folder: Path, suffix: str) -> dict[int, Path]:
    return {int(p.stem): p for p in folder.glob(f"*{suffix}") if p.stem.isdigit()}


def resize_nearest(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize (H', W', ...) -> (height, width, ...), pixel centres aligned."""
    h, w = image.shape[:2]
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(int), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(int), w - 1)
    return image[rows[:, None], cols[None, :]]


class ScanNetScene:
    """One exported ScanNet scene.

    root: the scene folder (``.../scene0000_00``).
    depth_scale: depth PNG units per metre (ScanNet: 1000, millimetres).
    principal_point: "opencv" (ScanNet's K, pixel centres at integers) or "colmap".
    """

    def __init__(self, root: Path, depth_scale: float = 1000.0, principal_point: str = "opencv"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"ScanNet scene folder not found: {self.root}")
        for sub in ("color", "depth", "pose", "intrinsic"):
            if not (self.root / sub).is_dir():
                raise FileNotFoundError(f"ScanNet scene folder {self.root} has no {sub}/ folder: {self.root / sub}")
        if principal_point not in ("opencv", "colmap"):
            raise ValueError(f"principal_point must be 'opencv' or 'colmap', not {principal_point!r}")
        self.name = self.root.name
        self.depth_scale = float(depth_scale)
        self._offset = 0.5 if principal_point == "opencv" else 0.0
        self.K_color = _intrinsics(self.root / "intrinsic" / "intrinsic_color.txt")
        self._K_depth: Optional[np.ndarray] = None
        self._poses: Optional[dict[int, np.ndarray]] = None
        self._colors: dict[int, Path] = {}
        self._depths: dict[int, Path] = {}

    # -- frames --------------------------------------------------------------------------------

    def frame_ids(self) -> list[int]:
        """Numerically sorted ids of the frames with colour, depth and a valid pose."""
        if self._poses is None:
            self._load_frames()
        return sorted(self._poses)

    def _load_frames(self):
        colors = _frame_ids(self.root / "color", ".jpg")
        depths = _frame_ids(self.root / "depth", ".png")
        missing = sorted(set(depths) - set(colors))
        if missing:
            raise FileNotFoundError(f"colour frame missing for depth frame {missing[0]} of {self.root} "
                                    f"({len(missing)} such frames): {self.root / 'color' / f'{missing[0]}.jpg'}")
        no_depth = sorted(set(colors) - set(depths))
        if no_depth:
            logger.warning("Skipping %d colour frames of %s without depth (e.g. %s).", len(no_depth), self.root,
                           colors[no_depth[0]])
        poses, invalid = {}, []
        for i in sorted(set(colors) & set(depths)):
            T = read_matrix4(self.root / "pose" / f"{i}.txt", "ScanNet pose file")
            if not np.isfinite(T).all():
                invalid.append(i)
                continue
            path = self.root / "pose" / f"{i}.txt"
            R = T[:3, :3]
            if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6) or np.abs(R @ R.T - np.eye(3)).max() > 1e-3 \
                    or np.linalg.det(R) < 0:
                raise FormatError(f"{path}: not a rigid camera-to-world transform: {T.tolist()}")
            poses[i] = T
        if invalid:
            logger.warning("Skipping %d frames of %s with invalid (-inf / NaN) poses: %s%s.", len(invalid),
                           self.name, invalid[:10], " ..." if len(invalid) > 10 else "")
        if not poses:
            raise FileNotFoundError(f"no frame of {self.root} has colour, depth and a valid pose")
        self._poses, self._colors, self._depths = poses, colors, depths

    def _check(self, i: int):
        if self._poses is None:
            self._load_frames()
        if i not in self._poses:
            raise KeyError(f"frame {i} of {self.root} is not available (missing files or an invalid pose)")

    # -- geometry ------------------------------------------------------------------------------

    def camera(self, i: int) -> dict:
        """COLMAP camera of colour frame i (intrinsic_color at the colour image's size)."""
        self._check(i)
        width, height = image_size(self._colors[i])
        K = self.K_color
        cx, cy = K[0, 2] + self._offset, K[1, 2] + self._offset
        if not (0.25 * width < cx < 0.75 * width and 0.25 * height < cy < 0.75 * height):
            logger.warning("%s: principal point (%.1f, %.1f) far from the centre of the %d x %d colour images "
                           "(exported at another size than intrinsic_color?).",
                           self.root / "intrinsic" / "intrinsic_color.txt", cx, cy, width, height)
        return make_camera(width, height, K[0, 0], K[1, 1], cx, cy)

    def depth_camera(self) -> dict:
        """COLMAP camera of the depth sensor (intrinsic_depth at the depth maps' size)."""
        if self._K_depth is None:
            self._K_depth = _intrinsics(self.root / "intrinsic" / "intrinsic_depth.txt")
        h, w = self._read_depth_raw(self.frame_ids()[0]).shape
        K = self._K_depth
        return make_camera(w, h, K[0, 0], K[1, 1], K[0, 2] + self._offset, K[1, 2] + self._offset)

    def world_from_camera(self, i: int) -> np.ndarray:
        """4 x 4 camera-to-world pose of frame i (ScanNet's pose file)."""
        self._check(i)
        return self._poses[i].copy()

    def cam_from_world(self, i: int) -> np.ndarray:
        return invert_pose(self.world_from_camera(i))

    def _read_depth_raw(self, i: int) -> np.ndarray:
        path = self._depths[i]
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise FormatError(f"{path}: not a readable PNG (truncated or corrupt?)")
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise FormatError(f"{path}: depth must be a single-channel 16-bit PNG (millimetres), got "
                              f"{depth.dtype} with shape {depth.shape}")
        return depth

    def depth(self, i: int, camera: Optional[dict] = None) -> np.ndarray:
        """Depth (H, W) in metres at the colour resolution (nearest neighbour), NaN where missing."""
        camera = self.camera(i) if camera is None else camera
        raw = resize_nearest(self._read_depth_raw(i), camera["width"], camera["height"])
        depth = raw.astype(np.float64) / self.depth_scale
        depth[raw == 0] = np.nan
        return depth

    def world_xyz(self, i: int) -> np.ndarray:
        """Per-pixel world coordinates (H, W, 3) of colour frame i, NaN where depth is missing."""
        camera = self.camera(i)
        depth = self.depth(i, camera)
        K = camera_matrix(camera)
        h, w = depth.shape
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # COLMAP coordinates of pixel centres
        xyz_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) * depth[..., None]
        return transform_points(self._poses[i], xyz_cam)

    # -- views ---------------------------------------------------------------------------------

    def view(self, i: int) -> View:
        """View of frame i: name ``scene/color/i.jpg``, colour camera, cam_from_world, XYZ on demand."""
        camera = self.camera(i)
        path = self._colors[i]
        name = f"{self.name}/color/{path.name}"
        return View(name, path, camera, self.cam_from_world(i), partial(self.world_xyz, i))

    def views(self) -> list[View]:
        return [self.view(i) for i in self.frame_ids()]

    def __repr__(self):
        return f"ScanNetScene({str(self.root)!r})"


def _check_not_unfinished(root: Path):
    """Refuse the scannet/ folder of a synthetic dataset whose generation was stopped (or is still running): its
    partial marker is beside the folder until the run completes."""
    from .synthetic.generate import PARTIAL_MARKER
    partial = root.parent / PARTIAL_MARKER
    if root.name == "scannet" and partial.is_file():
        try:
            marker = json.loads(partial.read_text())
            what = f"preset {marker['preset']!r}, seed {marker['seed']}"
        except (OSError, ValueError, KeyError, TypeError):
            what = "the same preset and seed"
        raise FileNotFoundError(
            f"{root} belongs to an unfinished synthetic generation ({partial} is there: the run was stopped or is "
            f"still running); run the generator on {root.parent} again with {what} (it resumes where it stopped), "
            "then read its sequences")


def list_scenes(root: Path, **kwargs) -> list[ScanNetScene]:
    """The scenes (sub-folders with a color/ folder) of a directory, sorted by name. The scannet/ folder of an
    unfinished synthetic generation is refused."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"ScanNet directory not found: {root}")
    _check_not_unfinished(root)
    scenes = [ScanNetScene(p, **kwargs) for p in sorted(root.iterdir()) if (p / "color").is_dir()]
    if not scenes:
        raise FileNotFoundError(f"no ScanNet scenes (sub-folders with color/) in {root}")
    return scenes
