"""Projection renderer: colours, dense features and keypoints of nearby real views in a target view.

RenderNet (section III.B) gives a virtual view the colours ``I_p`` and local features ``F_p``
projected from nearby real views. Every source pixel with a known world point is splatted into
the target with a z-buffer; a point is kept only where its depth is within a tolerance of the
nearest depth at its target pixel (the occlusion test by a coarse depth of the target, built here
from the database views' own per-pixel 3D), and the kept points are averaged per pixel.

Conventions (see geometry.py):
- cameras are COLMAP dicts, poses ``cam_from_world`` 4 x 4, 2D points in hloc's convention (the
  centre of the top-left pixel is (0, 0)): a world point projects to ``K @ X - 0.5`` and lands in
  pixel ``round(K @ X - 0.5)``;
- a dense descriptor map ``(n, h, w)`` of stride ``s`` (8 for XFeat / SuperPoint) covers its
  view's image ``(H, W)``: the network saw the image resized to ``(s h, s w)`` and cell ``(j, i)``
  sits at pixel ``(s i + o, s j + o)`` of that resized image, ``o = conf["cell_offset"]`` (0 by
  default: cell (j, i) at pixel (8 i, 8 j) when the sides are multiples of 32), i.e. at pixel
  ``x = (s i + o + 0.5) W / (s w) - 0.5`` of the view's image. The target's feature grid follows
  the same rule with XFeat's sizes (sides rounded down to multiples of 32), so ``F_p`` is laid
  out like the teacher's map on a real image of the target view.

Main API: :class:`SourceView`, :func:`select_sources`, :func:`render` (one target) and
:func:`render_batch` (several targets of one size in one pass), :func:`merge_keypoints`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from . import logger
from .conf import merge_conf
from .geometry import camera_matrix
from .teachers.xfeat import network_size, sample_dense_descriptors

default_conf = {
    "depth_tolerance": 0.03,      # relative: kept if z <= z_min * (1 + rel) + abs
    "depth_tolerance_abs": 0.02,  # metres
    "min_depth": 1e-3,            # points closer to the target camera are dropped (metres)
    # Coarse depth used for the occlusion tests: a point magnified by s target pixels per source
    # pixel also writes its depth into the pixels within ceil((s - 1.1) / 2) of its own (at most
    # this radius), so that a near surface seen from afar still hides what lies behind it.
    "zbuffer_radius": 2,
    # Also close 1-pixel cracks of the coarse depth (rounding holes of the splat): a pixel between two
    # opposite neighbours (left-right or up-down) that are both nearer takes the farther of them, so
    # that nothing behind a surface leaks through its holes; edges and corners are untouched.
    "fill_cracks": True,
    # Fill I_p's holes: a source point writes one colour pixel, so where a source is magnified (the target nearer
    # the surface than the source was) I_p is a grid of dots. A pixel with no colour that the coarse depth covers
    # takes the mean colour of the coloured pixels within this radius whose nearest point lies on its surface
    # (depth within the tolerance above of the coarse depth there), and joins image_mask. 0: off (the default
    # until measured on the development set; see docs/results.md).
    "fill_holes": 0,
    "feature_stride": 8,
    "feature_grid": "xfeat",      # target grid: 'xfeat' (sides rounded down to multiples of 32) or 'floor' (H // s)
    "cell_offset": 0.0,           # pixel of cell (j, i) in the resized image: (s i + o, s j + o)
    "feature_supersample": 1,     # points per cell side splatted from each source map (bilinear in between)
    "normalize_features": False,  # L2-normalise the source maps (per cell) before splatting
    "keypoint_xyz": "nearest",    # 3D of a keypoint: 'nearest' pixel, or 'bilinear' (nearest where a corner is NaN)
    "merge_radius": 2.0,          # px; 0 disables merging
    "max_keypoints": 4096,        # after merging, highest scores first; None or <= 0: all
}


# --------------------------------------------------------------------------------------
# Source views
# --------------------------------------------------------------------------------------

def _tensor(x, dtype=torch.float32, device=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device if device is not None else x.device, dtype=dtype)
    return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=device)


def unproject_depth(depth: torch.Tensor, camera: dict, cam_from_world: torch.Tensor) -> torch.Tensor:
    """World XYZ (H, W, 3) of a z-depth map (H, W) (0, NaN or inf = unknown -> NaN).

    ``camera`` is the camera of the depth map itself (scale it first if the depth is at another
    resolution than the intrinsics were given for).
    """
    H, W = depth.shape
    K = _tensor(camera_matrix(camera), device=depth.device)
    v, u = torch.meshgrid(torch.arange(H, device=depth.device, dtype=torch.float32),
                          torch.arange(W, device=depth.device, dtype=torch.float32), indexing="ij")
    rays = torch.stack([u + 0.5, v + 0.5, torch.ones_like(u)], -1) @ torch.linalg.inv(K).T
    d = depth.float()
    d = torch.where(torch.isfinite(d) & (d > 0), d, d.new_tensor(float("nan")))
    p_cam = rays * d[..., None]
    T = torch.linalg.inv(_tensor(cam_from_world, torch.float64, depth.device)).float()
    return p_cam @ T[:3, :3].T + T[:3, 3]


@dataclass
class SourceView:
    """A real view whose colours and features are projected into virtual views.

    image: (3, H, W) float in [0, 1].
    xyz: (H, W, 3) float32 world points of the pixels, NaN where unknown.
    camera: COLMAP camera dict of the image (H, W).
    cam_from_world: (4, 4) float64.
    dense: (n, h, w) teacher descriptor map of the image (see the module docstring for its grid).
    keypoints: (N, 2) teacher keypoints in pixels of ``image``, hloc convention.
    scores: (N,) keypoint scores.
    descriptors: (n, N) sparse descriptors, or None: then they are sampled from ``dense`` at the
        keypoints with the teacher's own sampler (XFeat's bicubic) when needed.
    name: the view's name (for messages and bookkeeping).

    Treat it as immutable: the first render caches the view's valid points, colours and cell points
    (about 30 MB for four 640 x 480 views), so that views reused across targets are not re-prepared;
    ``to(device)`` returns a copy with an empty cache.
    """

    image: torch.Tensor
    xyz: torch.Tensor
    camera: dict
    cam_from_world: torch.Tensor
    dense: torch.Tensor
    keypoints: torch.Tensor
    scores: torch.Tensor
    descriptors: Optional[torch.Tensor] = None
    name: str = ""
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        H, W = self.image.shape[-2:]
        if self.image.dim() != 3 or self.image.shape[0] != 3:
            raise ValueError(f"SourceView {self.name}: image must be (3, H, W), got {tuple(self.image.shape)}")
        if tuple(self.xyz.shape) != (H, W, 3):
            raise ValueError(f"SourceView {self.name}: xyz {tuple(self.xyz.shape)} does not match the image "
                             f"{(H, W)}; resize it (nearest) to the image first")
        if (self.camera["width"], self.camera["height"]) != (W, H):
            raise ValueError(f"SourceView {self.name}: camera is {self.camera['width']} x {self.camera['height']}, "
                             f"image is {W} x {H}")
        if self.dense.dim() != 3:
            raise ValueError(f"SourceView {self.name}: dense map must be (n, h, w), got {tuple(self.dense.shape)}")
        if self.keypoints.dim() != 2 or self.keypoints.shape[-1] != 2 or self.scores.shape != self.keypoints.shape[:1]:
            raise ValueError(f"SourceView {self.name}: keypoints (N, 2) and scores (N,) expected, got "
                             f"{tuple(self.keypoints.shape)} and {tuple(self.scores.shape)}")
        if self.descriptors is not None and self.descriptors.shape != (self.dense.shape[0], len(self.keypoints)):
            raise ValueError(f"SourceView {self.name}: descriptors must be (n, N) = "
                             f"{(self.dense.shape[0], len(self.keypoints))}, got {tuple(self.descriptors.shape)}")

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of the image."""
        return int(self.image.shape[-1]), int(self.image.shape[-2])

    @property
    def device(self) -> torch.device:
        return self.xyz.device

    def to(self, device) -> "SourceView":
        """A copy on ``device``."""
        mv = lambda x: None if x is None else x.to(device)  # noqa: E731
        return replace(self, image=mv(self.image), xyz=mv(self.xyz), cam_from_world=mv(self.cam_from_world),
                       dense=mv(self.dense), keypoints=mv(self.keypoints), scores=mv(self.scores),
                       descriptors=mv(self.descriptors), _cache={})

    def sparse_descriptors(self) -> torch.Tensor:
        """(n, N) descriptors at the keypoints: the given ones, or the dense map sampled by XFeat's rule."""
        if self.descriptors is not None:
            return self.descriptors
        if "descriptors" not in self._cache:
            n, h, w = self.dense.shape
            if len(self.keypoints) == 0:
                self._cache["descriptors"] = self.dense.new_zeros((n, 0))
            else:
                self._cache["descriptors"] = sample_dense_descriptors(
                    self.dense[None].float(), self.keypoints[None].float(), self.size)[0]
        return self._cache["descriptors"]

    @classmethod
    def from_arrays(cls, image, xyz, camera: dict, cam_from_world, features: dict,
                    features_image_size=None, name: str = "", device=None) -> "SourceView":
        """From arrays: ``image`` (H, W, 3) uint8 / float in [0, 1] or (3, H, W) tensor, ``xyz`` (H, W, 3),
        and teacher outputs ``features`` with ``dense_descriptors`` (n, h, w) or (1, n, h, w),
        ``keypoints`` (N, 2) or (1, N, 2), ``scores`` and optionally ``descriptors`` (n, N).

        features_image_size: (W, H) of the image the teacher ran on, when it is not the view's image
            (its keypoints are rescaled to the view's image; the dense map covers any size).
        """
        img = image if isinstance(image, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(image))
        if img.dim() == 3 and img.shape[-1] == 3 and img.shape[0] != 3:
            img = img.permute(2, 0, 1)
        img = img.to(device) if device is not None else img
        img = img.float() / 255.0 if not torch.is_floating_point(img) else img.float()
        device = img.device
        H, W = img.shape[-2:]

        def unbatch(x, dim):
            x = _tensor(x, torch.float32, device)
            if x.dim() == dim + 1:
                if x.shape[0] != 1:
                    raise ValueError(f"SourceView.from_arrays: features of one image expected, got batch {x.shape[0]}")
                x = x[0]
            return x

        if "dense_descriptors" not in features:
            raise KeyError("SourceView needs the teacher's dense map: run the teacher with conf dense=True")
        dense = unbatch(features["dense_descriptors"], 3)
        kp = unbatch(features["keypoints"], 2)
        scores = unbatch(features["scores"], 1)
        desc = unbatch(features["descriptors"], 2) if features.get("descriptors") is not None else None
        valid = scores > 0  # drop XFeat's batch padding (score 0, keypoint -1)
        if not bool(valid.all()):
            kp, scores = kp[valid], scores[valid]
            desc = desc[:, valid] if desc is not None else None
        if features_image_size is not None and tuple(int(s) for s in features_image_size) != (W, H):
            ratio = kp.new_tensor([W / float(features_image_size[0]), H / float(features_image_size[1])])
            kp = (kp + 0.5) * ratio - 0.5
        return cls(image=img, xyz=_tensor(xyz, torch.float32, device), camera=dict(camera),
                   cam_from_world=_tensor(cam_from_world, torch.float64, device), dense=dense,
                   keypoints=kp, scores=scores, descriptors=desc, name=name)

    @classmethod
    def from_depth(cls, image, depth, camera: dict, cam_from_world, features: dict,
                   features_image_size=None, name: str = "", device=None) -> "SourceView":
        """Like :meth:`from_arrays` with a z-depth map (H, W) of the image's size instead of XYZ."""
        depth = _tensor(depth, torch.float32, device)
        xyz = unproject_depth(depth, camera, _tensor(cam_from_world, torch.float64, depth.device))
        return cls.from_arrays(image, xyz, camera, cam_from_world, features, features_image_size, name, device)

    @classmethod
    def from_view(cls, view, features, image=None, features_image_size=None, device=None) -> "SourceView":
        """From a dataset :class:`~hloc_rendernet.datasets.base.View` (camera, pose, ``world_xyz()``).

        features: the teacher outputs of the view's image (see :meth:`from_arrays`), or a teacher
            model (XFeat with ``dense=True``) to run on it now.
        image: the view's image (H, W, 3) uint8, read from ``view.image_path`` if None.
        """
        if image is None:
            from .extract_features import read_image
            image = read_image(Path(view.image_path))
        if callable(features) and not isinstance(features, dict):
            model = features
            x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
            param = next(model.parameters(), None)
            x = x.to(param.device if param is not None else device or "cpu")
            with torch.no_grad():
                features = model({"image": x})
            features_image_size = None
        xyz = view.world_xyz()
        return cls.from_arrays(image, xyz, view.camera, view.cam_from_world, features,
                               features_image_size, name=view.name, device=device)


# --------------------------------------------------------------------------------------
# Source selection
# --------------------------------------------------------------------------------------

def _centers_axes(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    centers = -np.einsum("nji,nj->ni", R, t)
    return centers, R[:, 2, :]  # optical axis in the world = third row of R


def select_sources(target_cam_from_world, candidate_poses, k: int = 4, max_distance: float = np.inf,
                   min_cos: float = 0.0, exclude: Optional[Sequence[int]] = None,
                   target_name: str = "target view") -> np.ndarray:
    """Indices of the ``k`` nearby real views to render a target from.

    target_cam_from_world: (4, 4); candidate_poses: (M, 4, 4) cam_from_world of the candidates.
    A candidate qualifies when its camera centre is within ``max_distance`` (metres) of the target's
    and the cosine between the two optical axes is at least ``min_cos``; of those, the ``k`` nearest
    by centre distance are returned (fewer if fewer qualify), nearest first, as int64 (<= k,).
    exclude: candidate indices never to return (e.g. the target itself when fine-tuning).
    Raises ValueError, naming ``target_name``, when no candidate qualifies.
    """
    T = np.asarray(target_cam_from_world.detach().cpu() if isinstance(target_cam_from_world, torch.Tensor)
                   else target_cam_from_world, dtype=np.float64)
    P = np.asarray(candidate_poses.detach().cpu() if isinstance(candidate_poses, torch.Tensor)
                   else candidate_poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(P) == 0:
        raise ValueError(f"No source view for {target_name}: there are no candidate views.")
    (c_t,), (a_t,) = _centers_axes(T[None])
    centers, axes = _centers_axes(P)
    dist = np.linalg.norm(centers - c_t, axis=1)
    cos = axes @ a_t
    ok = (dist <= max_distance) & (cos >= min_cos)
    if exclude is not None:
        ok[np.asarray(list(exclude), dtype=np.int64)] = False
    if not ok.any():
        raise ValueError(
            f"No source view for {target_name}: none of the {len(P)} candidates is within {max_distance} m "
            f"with a viewing direction cosine >= {min_cos} (nearest at {dist.min():.2f} m, best cosine "
            f"{cos.max():.2f}).")
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(dist[idx], kind="stable")][: max(int(k), 1)]
    return idx.astype(np.int64)


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------

def feature_grid_size(width: int, height: int, conf: dict | None = None) -> tuple[int, int]:
    """(h, w) of the target feature grid of an image ``width`` x ``height``."""
    conf = {**default_conf, **(conf or {})}
    s = conf["feature_stride"]
    if conf["feature_grid"] == "xfeat":
        Hn, Wn = network_size(height, width)
    elif conf["feature_grid"] == "floor":
        Hn, Wn = max(s, height // s * s), max(s, width // s * s)
    else:
        raise ValueError(f"Unknown feature_grid {conf['feature_grid']!r} (expected 'xfeat' or 'floor')")
    return Hn // s, Wn // s


def cell_to_pixel(c: torch.Tensor, cells: int, pixels: int, stride: int, offset: float) -> torch.Tensor:
    """Pixel coordinate (hloc convention) in an image of ``pixels`` of a cell coordinate of a map of ``cells``."""
    return (stride * c + offset + 0.5) * (pixels / (stride * cells)) - 0.5


def pixel_to_cell(x: torch.Tensor, cells: int, pixels: int, stride: int, offset: float) -> torch.Tensor:
    """Inverse of :func:`cell_to_pixel`."""
    return ((x + 0.5) * (stride * cells / pixels) - 0.5 - offset) / stride


def _project(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor):
    """points (P, 3) world -> uv (P, 2) hloc convention, depth (P,)."""
    p = points @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    uvw = p @ K.T
    uv = uvw[:, :2] / uvw[:, 2:3] - 0.5
    return uv, z


def _sample_xyz(xyz: torch.Tensor, uv: torch.Tensor, mode: str) -> torch.Tensor:
    """World points (N, 3) of a view's XYZ map (H, W, 3) at 2D points uv (N, 2), hloc convention."""
    H, W = xyz.shape[:2]
    ui = uv[:, 0].round().long().clamp(0, W - 1)
    vi = uv[:, 1].round().long().clamp(0, H - 1)
    nearest = xyz[vi, ui]
    if mode == "nearest":
        return nearest
    if mode != "bilinear":
        raise ValueError(f"Unknown keypoint_xyz {mode!r} (expected 'nearest' or 'bilinear')")
    u0 = uv[:, 0].floor().clamp(0, W - 2)
    v0 = uv[:, 1].floor().clamp(0, H - 2)
    du = (uv[:, 0] - u0).clamp(0, 1)[:, None]
    dv = (uv[:, 1] - v0).clamp(0, 1)[:, None]
    u0, v0 = u0.long(), v0.long()
    p = ((1 - du) * (1 - dv) * xyz[v0, u0] + du * (1 - dv) * xyz[v0, u0 + 1]
         + (1 - du) * dv * xyz[v0 + 1, u0] + du * dv * xyz[v0 + 1, u0 + 1])
    return torch.where(torch.isfinite(p).all(-1, keepdim=True), p, nearest)


def _source_cells(src: SourceView, conf: dict):
    """World points (P, 3) and descriptors (P, n) of a source's dense map, ``feature_supersample``^2 per cell."""
    key = ("cells", conf["feature_stride"], conf["cell_offset"], conf["feature_supersample"],
           conf["normalize_features"])
    if key in src._cache:
        return src._cache[key]
    s, o, ss = conf["feature_stride"], conf["cell_offset"], int(conf["feature_supersample"])
    dense = src.dense.float()
    if conf["normalize_features"]:
        dense = F.normalize(dense, dim=0)
    n, h, w = dense.shape
    W, H = src.size
    dev = dense.device
    sub = (torch.arange(ss, device=dev, dtype=torch.float32) + 0.5) / ss - 0.5
    cy = (torch.arange(h, device=dev, dtype=torch.float32)[:, None] + sub).reshape(-1)
    cx = (torch.arange(w, device=dev, dtype=torch.float32)[:, None] + sub).reshape(-1)
    cy, cx = torch.meshgrid(cy, cx, indexing="ij")
    if ss == 1:
        desc = dense.reshape(n, -1)
    else:  # bilinear in cell coordinates (cell centres at integers), clamped at the border
        grid = torch.stack([cx.clamp(0, w - 1) / max(w - 1, 1) * 2 - 1,
                            cy.clamp(0, h - 1) / max(h - 1, 1) * 2 - 1], -1)
        desc = F.grid_sample(dense[None], grid[None], mode="bilinear", align_corners=True)[0].reshape(n, -1)
    uv = torch.stack([cell_to_pixel(cx, w, W, s, o), cell_to_pixel(cy, h, H, s, o)], -1).reshape(-1, 2)
    inside = (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
    pts = _sample_xyz(src.xyz, uv, "nearest")
    valid = inside & torch.isfinite(pts).all(-1)
    # descriptors stored per point (P, n): the render gathers and sums rows, not strided columns
    out = (pts[valid], desc[:, valid].T.contiguous())
    src._cache[key] = out
    return out


def _source_points(src: SourceView):
    """Valid world points (P, 3), colours (P, 3), their depth in the source camera (P,) and their bounding
    box (2, 3) float64 (min, max)."""
    if "points" not in src._cache:
        pts = src.xyz.reshape(-1, 3)
        valid = torch.nonzero(torch.isfinite(pts).all(-1)).squeeze(1)
        pts = pts.index_select(0, valid)  # index_select: many times faster than a boolean mask on the CPU
        col = src.image.reshape(3, -1).T.float().index_select(0, valid)
        T = src.cam_from_world.float()
        z = pts @ T[2, :3] + T[2, 3]
        box = torch.stack([pts.min(0).values, pts.max(0).values]).double() if len(pts) else None
        src._cache["points"] = (pts, col, z, box)
    return src._cache["points"]


def _source_keypoints(src: SourceView, mode: str):
    """The keypoints' world points (N, 3) (NaN where unknown) and their descriptors (N, n) (float32)."""
    key = ("keypoints", mode)
    if key not in src._cache:
        p3 = _sample_xyz(src.xyz, src.keypoints.float(), mode)
        src._cache[key] = (p3, src.sparse_descriptors().T.float().contiguous())
    return src._cache[key]


def _outside(box: Optional[torch.Tensor], P: torch.Tensor, W: int, H: int, min_depth: float) -> bool:
    """True when no point of the box (2, 3) (min, max) can land in a pixel of the W x H target of the (3, 4)
    projection P: the whole box lies beyond one side of the frustum (z <= min_depth, u < 0, u >= W z, v < 0,
    or v >= H z, with uvw = P [X; 1]), by a margin far above the float32 rounding of the projection.

    A linear function's extremes over a box are at its corners (the 8 corners in float64), so a True is
    exact: skipping the source changes nothing.
    """
    if box is None:
        return True
    corners = torch.stack(torch.meshgrid(box[:, 0], box[:, 1], box[:, 2], indexing="ij"), -1).reshape(-1, 3)
    Pd = P.double()
    uvw = corners @ Pd[:, :3].T + Pd[:, 3]  # (8, 3)
    scale = corners.abs().max(0).values @ Pd[:, :3].abs().T + Pd[:, 3].abs()  # (3,) magnitude of the terms
    tol = 1e-4 * float(scale.max()) + 1e-6
    u, v, z = uvw[:, 0], uvw[:, 1], uvw[:, 2]
    return bool((z.max() < min_depth - tol) | (u.max() < -tol) | ((u - W * z).min() > tol)
                | (v.max() < -tol) | ((v - H * z).min() > tol))


def _focal(K: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(K[0, 0] * K[1, 1])


def _min_filter(x: torch.Tensor, r: int) -> torch.Tensor:
    """(B, 1, H, W) minimum over the (2r + 1)^2 window around each pixel, outside = inf.

    Equal to ``-F.max_pool2d(-x, 2 r + 1, stride=1, padding=r)`` exactly (a minimum is exact and separable),
    several times faster on the CPU for one channel: a row pass and a column pass of shifted minima.
    """
    H, W = x.shape[-2:]
    p = F.pad(x, (r, r, 0, 0), value=float("inf"))
    y = p[..., :, 0:W]
    for d in range(1, 2 * r + 1):
        y = torch.minimum(y, p[..., :, d:d + W])
    p = F.pad(y, (0, 0, r, r), value=float("inf"))
    y = p[..., 0:H, :]
    for d in range(1, 2 * r + 1):
        y = torch.minimum(y, p[..., d:d + H, :])
    return y


def _fill_cracks(zb: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) depth with 1-pixel holes between nearer opposite neighbours filled (see the conf)."""
    H, W = zb.shape[-2:]
    p = F.pad(zb, (1, 1, 1, 1), value=float("inf"))
    at = lambda dy, dx: p[..., 1 + dy:1 + dy + H, 1 + dx:1 + dx + W]  # noqa: E731
    fill = None
    for (ay, ax), (by, bx) in (((0, -1), (0, 1)), ((-1, 0), (1, 0))):
        f = torch.maximum(at(ay, ax), at(by, bx))
        fill = f if fill is None else torch.minimum(fill, f)
    return torch.minimum(zb, fill)


def _fill_holes(image: torch.Tensor, mask: torch.Tensor, z_point: torch.Tensor, z_coarse: torch.Tensor, r: int,
                rel: float, tol_abs: float) -> tuple[torch.Tensor, torch.Tensor]:
    """I_p with its holes filled (the conf's ``fill_holes``): image (B, 3, H, W), mask (B, H, W) bool,
    z_point (B, 1, H, W) the nearest point's depth per pixel (inf: none), z_coarse (B, 1, H, W) the coarse depth.

    A pixel outside the mask where z_coarse is finite takes the mean colour of the masked pixels q within the
    (2r + 1)^2 window with z_point[q] <= z_coarse * (1 + rel) + tol_abs (its own surface, not one behind it);
    one pass over the window's offsets (no iteration: a hole wider than 2r + 1 stays a hole)."""
    H, W = image.shape[-2:]
    hole = ~mask[:, None] & torch.isfinite(z_coarse)
    if not bool(hole.any()):
        return image, mask
    valid = mask[:, None].to(image.dtype)
    pc = F.pad(image * valid, (r, r, r, r))
    pv = F.pad(valid, (r, r, r, r))
    pz = F.pad(z_point, (r, r, r, r), value=float("inf"))
    limit = z_coarse * (1 + rel) + tol_abs
    csum, n = torch.zeros_like(image), torch.zeros_like(valid)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            w = pv[..., dy:dy + H, dx:dx + W] * (pz[..., dy:dy + H, dx:dx + W] <= limit)
            csum += pc[..., dy:dy + H, dx:dx + W] * w
            n += w
    filled = hole & (n > 0)
    image = torch.where(filled, csum / n.clamp(min=1), image)
    return image, mask | filled[:, 0]


def merge_keypoints(keypoints: torch.Tensor, scores: torch.Tensor, groups: torch.Tensor,
                    radius: float, max_iterations: int = 50) -> torch.Tensor:
    """Keep mask (M,) after merging keypoints of different groups (sources) closer than ``radius``.

    keypoints (M, 2), scores (M,), groups (M,) int. Rule: keypoints are ranked by score (ties: lower
    group, then lower index); going down the ranking, a keypoint is dropped when a kept keypoint of
    another group ranked above it lies within ``radius`` px (greedy NMS across groups, computed by a
    vectorized fixed-point iteration). Keypoints of one group never merge with each other. The kept
    keypoint keeps its own position, 3D point, score and descriptor: nothing is averaged.
    """
    M = len(keypoints)
    keep = torch.ones(M, dtype=torch.bool, device=keypoints.device)
    if M < 2 or radius <= 0:
        return keep
    order = torch.from_numpy(np.lexsort((np.arange(M), groups.cpu().numpy(), -scores.detach().cpu().double().numpy())))
    rank = torch.empty(M, dtype=torch.long)
    rank[order] = torch.arange(M)
    rank = rank.to(keypoints.device)

    # Hash keypoints into square cells of side >= radius: neighbours within the radius lie in the
    # 3 x 3 block of cells around a keypoint's cell; cells are looked up in a dense table.
    lo = keypoints.min(0).values.double()
    extent = (keypoints.max(0).values.double() - lo).clamp(min=1.0)
    side = max(float(radius), float(torch.sqrt(extent.prod() / 2 ** 22)))  # at most ~4M cells
    cell = torch.floor((keypoints.double() - lo) / side).long() + 1
    nx, ny = int(cell[:, 0].max()) + 2, int(cell[:, 1].max()) + 2
    key = cell[:, 1] * nx + cell[:, 0]
    sidx = torch.argsort(key)
    counts = torch.bincount(key, minlength=nx * ny)
    starts = torch.cumsum(counts, 0) - counts
    offsets = torch.tensor([dy * nx + dx for dy in (-1, 0, 1) for dx in (-1, 0, 1)], device=key.device)
    nkey = key[:, None] + offsets  # (M, 9), always inside the table thanks to the border of empty cells
    ncount = counts[nkey]
    qi, qo = torch.nonzero(ncount, as_tuple=True)  # (keypoint, occupied neighbour cell) pairs
    nc = ncount[qi, qo]
    i = torch.repeat_interleave(qi, nc)
    first = torch.repeat_interleave(starts[nkey[qi, qo]], nc)
    within = torch.arange(len(i), device=key.device) - torch.repeat_interleave(torch.cumsum(nc, 0) - nc, nc)
    j = sidx[first + within]  # candidate pairs (i, j): j in a cell next to i's
    rival = (groups[j] != groups[i]) & (rank[j] < rank[i])
    i, j = i[rival], j[rival]
    rival = ((keypoints[j] - keypoints[i]) ** 2).sum(-1) <= radius ** 2
    i, j = i[rival], j[rival]  # keypoint i is dropped if its better rival j is kept
    if len(i) == 0:
        return keep
    for _ in range(max_iterations):  # converges to greedy NMS within the longest chain of rivals
        new = torch.zeros(M, dtype=torch.long, device=keep.device).index_add_(0, i, keep[j].long()) == 0
        if torch.equal(new, keep):
            break
        keep = new
    else:
        logger.warning("merge_keypoints: the merge did not converge; some keypoints may be over-merged.")
    return keep


def render(target_camera: dict, target_cam_from_world, sources: Sequence[SourceView],
           conf: dict | None = None) -> dict:
    """Render colours, dense features and keypoints of ``sources`` into one target view.

    target_camera: COLMAP camera dict (H, W); target_cam_from_world: (4, 4);
    sources: SourceViews, all on one device (the output's).
    Returns a dict of tensors:
      image (3, H, W) float mean colour of the kept points, 0 where none; image_mask (H, W) bool;
      depth (H, W) coarse depth used for the occlusion tests (inf where empty);
      features (n, h, w) mean of the kept source cells (h, w = :func:`feature_grid_size`), 0 where none;
      feature_mask (h, w) bool;
      keypoints (M, 2) hloc convention in the target (exact projections, not rounded), highest score first;
      points3d (M, 3) world; source (M,) int64 index into ``sources``; source_keypoint (M,) int64 index
      into that source's keypoints; scores (M,); descriptors (n, M) the source's descriptors at the
      source keypoint (projected, un-revised: the paper's "w/o local").
    """
    return render_batch([target_camera], [target_cam_from_world], [sources], conf)[0]


def render_batch(target_cameras: Sequence[dict], target_poses, sources: Sequence[Sequence[SourceView]],
                 conf: dict | None = None) -> list[dict]:
    """:func:`render` for B targets of one image size at once (one z-buffer pass for all).

    target_cameras: B camera dicts of the same size; target_poses: (B, 4, 4) or B (4, 4);
    sources: B lists of SourceViews (the same view may appear in several lists).
    Returns B dicts as :func:`render` returns.
    """
    conf = merge_conf(default_conf, conf, "render")
    B = len(target_cameras)
    if len(sources) != B or len(target_poses) != B:
        raise ValueError(f"render_batch: {B} cameras, {len(target_poses)} poses and {len(sources)} source lists")
    if B == 0:
        return []
    W, H = int(target_cameras[0]["width"]), int(target_cameras[0]["height"])
    if any((int(c["width"]), int(c["height"])) != (W, H) for c in target_cameras):
        raise ValueError("render_batch: all targets must have the same image size (group them by size)")
    for b, srcs in enumerate(sources):
        if len(srcs) == 0:
            raise ValueError(f"render: no source view for target {b}")
    device = sources[0][0].device
    n = sources[0][0].dense.shape[0]
    for srcs in sources:
        for s in srcs:
            if s.device != device:
                raise ValueError(f"render: source {s.name} is on {s.device}, others on {device}")
            if s.dense.shape[0] != n:
                raise ValueError(f"render: source {s.name} has {s.dense.shape[0]}-d features, others {n}-d")
    Ks = [_tensor(camera_matrix(c), device=device) for c in target_cameras]
    Ts = [_tensor(T, torch.float64, device).float() for T in target_poses]
    Ps = [K @ T[:3] for K, T in zip(Ks, Ts)]  # (3, 4) projection matrices
    rel, tol_abs, min_depth = conf["depth_tolerance"], conf["depth_tolerance_abs"], conf["min_depth"]
    R_max = int(conf["zbuffer_radius"])
    HW = H * W
    trash = B * HW  # visible(): projections outside the target read the extra inf bin of the depth

    def to_pixels(uv, z, b):
        """Linear pixel index over the batch (``trash`` where invalid) and validity of projections uv (P, 2)
        (hloc convention) of depth z (P,): the pixel of a point is round(uv) (ties up)."""
        uvi = (uv + 0.5).floor_()
        ui, vi = uvi[:, 0], uvi[:, 1]
        ok = (z > min_depth) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)  # False for NaN
        if HW < 2 ** 24:  # exact in float32 (integers below 2^24)
            idx = torch.where(ok, (ui + vi * W).long() + b * HW, trash)
        else:
            idx = torch.where(ok, vi.clamp(0, H - 1).long() * W + ui.clamp(0, W - 1).long() + b * HW, trash)
        return idx, ok

    # --- colours and the coarse depth -------------------------------------------------------
    # Each source's points are projected once and compacted to those that land in the target (the rest
    # can neither write a depth nor a colour); a source whose bounding box lies outside the target's
    # frustum is skipped whole (see _outside).
    zb = torch.full((B * HW,), float("inf"), device=device)
    splats = []  # (b, source index, selected points, their pixel, depth, (pixel, depth, radius) of big ones)
    for b, srcs in enumerate(sources):
        for j, s in enumerate(srcs):
            pts, col, z_src, box = _source_points(s)
            if _outside(box, Ps[b], W, H, min_depth):
                continue
            uvw = torch.addmm(Ps[b][:, 3], pts, Ps[b][:, :3].T)
            z = uvw[:, 2]
            uvi = (uvw[:, :2] / z[:, None]).floor_()  # the pixel of a point: round(K X / z - 0.5), ties up
            ui, vi = uvi[:, 0], uvi[:, 1]
            ok = (z > min_depth) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)  # False for NaN
            sel = torch.nonzero(ok).squeeze(1)
            z = z.index_select(0, sel)
            idx = (ui + vi * W).index_select(0, sel).long() + b * HW  # exact: integers below 2^24
            zb.scatter_reduce_(0, idx, z, reduce="amin", include_self=True)
            big = None
            if R_max > 0:  # target pixels per source pixel -> splat radius of the coarse depth
                focal_src = _focal(_tensor(camera_matrix(s.camera), device=device))
                mag = z_src.index_select(0, sel) / z * (_focal(Ks[b]) / focal_src)
                rad = torch.ceil((mag - 1.1) / 2).clamp_(0, R_max)
                # only the points with a radius > 0 take part in the dilation passes: keep just those
                bsel = torch.nonzero(rad > 0).squeeze(1)
                big = (idx.index_select(0, bsel), z.index_select(0, bsel), rad.index_select(0, bsel))
            splats.append((b, j, sel, idx, z, big))
    zbuf = zb.view(B, 1, H, W)
    r_used = int(max([float(big[2].max()) for *_, big in splats if big is not None and len(big[2])] or [0]))
    # The depths of radius r dilated by a (2r + 1)^2 minimum: min over r of minfilter_r(z_r). A minimum filter
    # of radius r is r of radius 1 (exactly: a minimum is exact), so the union is computed from the largest
    # radius down, min(z_r, minfilter_1(...)), with one radius-1 filter per level.
    acc = None
    for r in range(r_used, 0, -1):
        zr = torch.full((B * HW,), float("inf"), device=device)
        for *_, (idx, z, rad) in (sp for sp in splats if sp[-1] is not None):
            at = torch.nonzero(rad == r).squeeze(1)
            zr.scatter_reduce_(0, idx.index_select(0, at), z.index_select(0, at), reduce="amin", include_self=True)
        zr = zr.view(B, 1, H, W)
        acc = zr if acc is None else torch.minimum(zr, _min_filter(acc, 1))
    if acc is not None:
        zbuf = torch.minimum(zbuf, _min_filter(acc, 1))
    if conf["fill_cracks"]:
        zbuf = _fill_cracks(zbuf)
    zbuf = zbuf.view(B, H, W)
    zflat = torch.cat([zbuf.reshape(-1), zbuf.new_full((1,), float("inf"))])
    count = torch.zeros(B * HW, device=device)
    csum = torch.zeros((B * HW, 3), device=device)
    for b, j, sel, idx, z, _ in splats:
        keep = torch.nonzero(z <= zflat.index_select(0, idx) * (1 + rel) + tol_abs).squeeze(1)
        idx = idx.index_select(0, keep)
        count += torch.bincount(idx, minlength=B * HW)
        csum.index_add_(0, idx, _source_points(sources[b][j])[1].index_select(0, sel.index_select(0, keep)))
    image = (csum / count.clamp(min=1)[:, None]).view(B, H, W, 3).permute(0, 3, 1, 2)
    image_mask = (count > 0).view(B, H, W)
    del splats
    if int(conf["fill_holes"]) > 0:
        image, image_mask = _fill_holes(image, image_mask, zb.view(B, 1, H, W), zbuf.view(B, 1, H, W),
                                        int(conf["fill_holes"]), rel, tol_abs)

    def visible(uv, z, b):
        """Mask of projections inside the target and not occluded (depth test against the coarse depth)."""
        pidx, ok = to_pixels(uv, z, b)
        return ok & (z <= zflat.index_select(0, pidx) * (1 + rel) + tol_abs)

    # --- dense features at 1/stride ----------------------------------------------------------
    s_, o_ = conf["feature_stride"], conf["cell_offset"]
    h_t, w_t = feature_grid_size(W, H, conf)
    cidx_l, desc_l = [], []
    for b, srcs in enumerate(sources):
        for s in srcs:
            pts, desc = _source_cells(s, conf)
            uv, z = _project(pts, Ks[b], Ts[b])
            cx = pixel_to_cell(uv[:, 0], w_t, W, s_, o_).round()
            cy = pixel_to_cell(uv[:, 1], h_t, H, s_, o_).round()
            ok = visible(uv, z, b) & (cx >= 0) & (cx <= w_t - 1) & (cy >= 0) & (cy <= h_t - 1)
            sel = torch.nonzero(ok).squeeze(1)
            cidx_l.append(b * h_t * w_t + cy.index_select(0, sel).long() * w_t + cx.index_select(0, sel).long())
            desc_l.append(desc.index_select(0, sel))
    cidx, desc = torch.cat(cidx_l), torch.cat(desc_l)
    ccount = torch.bincount(cidx, minlength=B * h_t * w_t).to(desc.dtype)
    fsum = torch.zeros((B * h_t * w_t, n), device=device, dtype=desc.dtype).index_add_(0, cidx, desc)
    features = (fsum / ccount.clamp(min=1)[:, None]).view(B, h_t, w_t, n).permute(0, 3, 1, 2).contiguous()
    feature_mask = (ccount > 0).view(B, h_t, w_t)

    # --- keypoints -----------------------------------------------------------------------------
    outputs = []
    max_kp = conf["max_keypoints"]
    for b, srcs in enumerate(sources):
        kp_l, p3_l, src_l, ski_l, sc_l, de_l = [], [], [], [], [], []
        for j, s in enumerate(srcs):
            if len(s.keypoints) == 0:
                continue
            p3, sdesc = _source_keypoints(s, conf["keypoint_xyz"])
            uv, z = _project(p3, Ks[b], Ts[b])
            ok = torch.isfinite(p3).all(-1) & visible(uv, z, b)
            ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
            sel = torch.nonzero(ok).squeeze(1)
            kp_l.append(uv.index_select(0, sel))
            p3_l.append(p3.index_select(0, sel))
            sc_l.append(s.scores.index_select(0, sel).float())
            src_l.append(torch.full_like(sel, j))
            ski_l.append(sel)
            de_l.append(sdesc.index_select(0, sel))
        if kp_l:
            kp, p3, sc = torch.cat(kp_l), torch.cat(p3_l), torch.cat(sc_l)
            src, ski, de = torch.cat(src_l), torch.cat(ski_l), torch.cat(de_l)
        else:
            kp, p3 = torch.zeros((0, 2), device=device), torch.zeros((0, 3), device=device)
            sc = torch.zeros(0, device=device)
            src = ski = torch.zeros(0, dtype=torch.long, device=device)
            de = torch.zeros((0, n), device=device)
        m = merge_keypoints(kp, sc, src, float(conf["merge_radius"]))
        sel = torch.nonzero(m).squeeze(1)
        order = torch.from_numpy(np.lexsort((ski[sel].cpu().numpy(), src[sel].cpu().numpy(),
                                             -sc[sel].cpu().double().numpy()))).to(device)
        sel = sel[order]
        if max_kp is not None and max_kp > 0:
            sel = sel[:max_kp]
        outputs.append({
            "image": image[b], "image_mask": image_mask[b], "depth": zbuf[b],
            "features": features[b], "feature_mask": feature_mask[b],
            "keypoints": kp[sel], "points3d": p3[sel], "source": src[sel], "source_keypoint": ski[sel],
            "scores": sc[sel], "descriptors": de[sel].T.contiguous(),
        })
    return outputs
