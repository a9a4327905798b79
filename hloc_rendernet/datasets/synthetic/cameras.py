"""Cameras and rendering: the cameras and poses of the database cutouts and of the queries, rendering a view,
sampling the query poses (localizable in principle) and their phone look, and the overlap of a query with a
view."""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ... import logger
from ...geometry import camera_center, camera_matrix, look_at_rotation, make_camera, pose_matrix, scale_camera
from ..inloc import IPHONE7_FOCAL
from .presets import BUILDING, CUTOUT_HFOV, CUTOUT_PITCHES, QUERY_SIZE, _knobs, _rng

if TYPE_CHECKING:
    from .scene import Scene

def cutout_camera(preset) -> dict:
    """Camera of the database cutouts (horizontal FOV 60 degrees, centred principal point)."""
    w, h = _knobs(preset)["cutout_size"]
    return make_camera(w, h, (w / 2) / np.tan(np.radians(CUTOUT_HFOV / 2)))


def cutout_pose(world_from_scan: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """cam_from_world of the cutout (yaw, pitch) of a scan."""
    R = look_at_rotation(yaw, pitch) @ world_from_scan[:3, :3].T
    return pose_matrix(R, -R @ world_from_scan[:3, 3])


def cutout_name(floor: str, scan_id: str, yaw: int, pitch: int) -> str:
    """Path of a cutout relative to the dataset root."""
    return f"database/cutouts/{floor}/{scan_id}/{BUILDING}_cutout_{scan_id}_{yaw}_{pitch}.jpg"


def query_camera() -> dict:
    """hloc's iPhone 7 camera of InLoc's queries: f = 4032 * 28 / 36, centred principal point."""
    w, h = QUERY_SIZE
    return make_camera(w, h, IPHONE7_FOCAL * w / 4032.0, cx=w / 2, cy=h / 2)


def camera_rays(camera: dict, cam_from_world: np.ndarray):
    """Origin (3,) and unit world directions (H * W, 3) of all pixels, row-major.

    The same rays as ``geometry.pixel_rays`` (K^-1 [u + 0.5, v + 0.5, 1]), computed per axis.
    """
    w, h = camera["width"], camera["height"]
    K = camera_matrix(camera)
    x = (np.arange(w, dtype=np.float64) + 0.5 - K[0, 2]) / K[0, 0]
    y = (np.arange(h, dtype=np.float64) + 0.5 - K[1, 2]) / K[1, 1]
    x, y = np.broadcast_to(x[None], (h, w)).ravel(), np.broadcast_to(y[:, None], (h, w)).ravel()
    inv_n = 1.0 / np.sqrt(x * x + y * y + 1.0)
    R = cam_from_world[:3, :3]
    d = np.empty((h * w, 3))
    for i in range(3):  # world = R^T cam
        d[:, i] = (R[0, i] * x + R[1, i] * y + R[2, i]) * inv_n
    return camera_center(cam_from_world), d


@lru_cache(maxsize=16)
def _tiles(w: int, h: int, size: int = 40) -> np.ndarray:
    """Tile index (H * W,) of each pixel, row-major: ray bundles for frustum culling."""
    tx = np.arange(w) // size
    ty = np.arange(h) // size
    t = (ty[:, None] * (tx[-1] + 1) + tx[None, :]).ravel()
    t.flags.writeable = False
    return t


def _render(scene: Scene, camera: dict, cam_from_world: np.ndarray, moved: bool = False) -> dict:
    w, h = camera["width"], camera["height"]
    o, d = camera_rays(camera, cam_from_world)
    K = camera_matrix(camera)
    out = scene.raycast(o, d, moved=moved, pixel_angle=1.0 / max(K[0, 0], K[1, 1]),
                        bundles=_tiles(w, h))
    return {"rgb": out["colors"].reshape(h, w, 3), "xyz": out["points"].reshape(h, w, 3),
            "depth": out["depth"].reshape(h, w), "material": out["material"].reshape(h, w)}


def render_view(scene: Scene, camera: dict, cam_from_world: np.ndarray, moved: bool = False):
    """Ray-cast a view: rgb (H, W, 3) uint8 and xyz_world (H, W, 3) float64 (NaN where no hit)."""
    out = _render(scene, camera, cam_from_world, moved)
    return out["rgb"], out["xyz"]


def _query_pose(position, yaw, pitch, roll) -> np.ndarray:
    c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ look_at_rotation(yaw, pitch)
    return pose_matrix(R, -R @ np.asarray(position))


def _coarse_query_camera(knobs) -> dict:
    w, h = knobs["query_render_size"]
    g = knobs["overlap_grid"]
    cw, ch = max(4, w // g), max(3, h // g)
    return scale_camera(query_camera(), cw / QUERY_SIZE[0], ch / QUERY_SIZE[1])


def _visible_fraction(scene: Scene, points: np.ndarray, n_total: int, tol: float, enough: float = np.inf) -> float:
    """Best fraction (over scans) of n_total pixels whose points a scan sees (in its cutouts' range).

    Scans are tried nearest first and the search stops at the first one that reaches ``enough``: the caller
    only compares the result with it, and on a floor of 40 scans this skips most of the ray casts.
    """
    best = 0.0
    if len(points) == 0:
        return 0.0
    vfov_deg = np.degrees(2 * np.arctan(0.75 * np.tan(np.radians(CUTOUT_HFOV / 2))))
    max_el = np.radians(max(CUTOUT_PITCHES) + 0.5 * vfov_deg)
    centre = points.mean(0)
    order = np.argsort([np.linalg.norm(T[:3, 3] - centre) for _, T in scene.scans], kind="stable")
    for i in order:
        c = scene.scans[i][1][:3, 3]
        d = points - c
        dist = np.linalg.norm(d, axis=1)
        el = np.arcsin(np.clip(d[:, 2] / np.maximum(dist, 1e-9), -1, 1))
        hit = scene.raycast(c, d)["depth"]
        ok = (np.abs(hit - dist) <= tol * dist) & (np.abs(el) < max_el)
        best = max(best, ok.sum() / n_total)
        if best >= enough:
            break
    return best


def _sample_query_poses(scene: Scene) -> list[np.ndarray]:
    knobs = scene.preset
    rng = _rng(scene.seed, scene.name, "queries")
    coarse = _coarse_query_camera(knobs)
    scan_xy = np.array([T[:2, 3] for _, T in scene.scans])
    areas = np.array([(r["interior"][2] - r["interior"][0]) * (r["interior"][3] - r["interior"][1])
                      for r in scene.rooms])
    req = {"depth": knobs["query_min_median_depth"], "tex": knobs["query_min_textured"],
           "vis": knobs["query_min_visible"], "dist": knobs["query_min_scan_dist"]}
    poses, tries = [], 0
    textured = scene.materials["textured"]
    while len(poses) < knobs["queries_per_floor"]:
        tries += 1
        if tries % 300 == 0:  # relax the requirements rather than fail on a small floor
            req = {k: v * 0.85 for k, v in req.items()}
            logger.warning(f"{scene.name}: relaxing query requirements to {req}")
        ri = int(rng.choice(len(areas), p=areas / areas.sum()))
        x0, y0, x1, y1 = scene.rooms[ri]["interior"]
        p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(*knobs["query_height"])])
        yaw = rng.uniform(0, 360)
        pitch = rng.uniform(-knobs["query_pitch"], knobs["query_pitch"])
        roll = rng.uniform(-knobs["query_roll"], knobs["query_roll"])
        nearest_scan = np.linalg.norm(scan_xy - p[:2], axis=1).min()
        if nearest_scan < req["dist"] or nearest_scan > knobs["query_max_scan_dist"]:
            continue
        if scene.distance_to_boxes(p[None], moved=True)[0] < knobs["query_clearance"]:
            continue
        T = _query_pose(p, yaw, pitch, roll)
        out = _render(scene, coarse, T, moved=True)
        depth, mat = out["depth"].ravel(), out["material"].ravel()
        if np.median(depth) < req["depth"]:
            continue
        if (textured[mat[mat >= 0]].sum() / mat.size) < req["tex"]:
            continue
        pts = out["xyz"].reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(1)]
        if _visible_fraction(scene, pts, depth.size, knobs["overlap_depth_tol"], req["vis"]) < req["vis"]:
            continue
        poses.append(T)
    return poses


def _phone_look(rgb: np.ndarray, rng, knobs) -> np.ndarray:
    """Another exposure, white balance, gamma, vignetting, blur and sensor noise (float 0..255)."""
    h, w = rgb.shape[:2]
    lin = (rgb.astype(np.float32) / 255) ** 2.2
    gain = np.exp(rng.uniform(*np.log(knobs["exposure"])))
    wb = np.exp(rng.normal(0, knobs["white_balance"], 3)).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    vig = (1 - knobs["vignetting"] * r2 / 2)[..., None]
    lin = np.clip(lin * np.float32(gain) * wb * vig, 0, 1)
    gamma = rng.uniform(*knobs["gamma"])
    out = lin ** np.float32(1 / (2.2 * gamma)) * 255
    if knobs["blur_sigma"] > 0:
        out = cv2.GaussianBlur(out, (0, 0), knobs["blur_sigma"])
    out = out + rng.normal(0, knobs["noise_sigma"], out.shape).astype(np.float32)
    return np.clip(out, 0, 255)


def render_query(scene: Scene, index: int) -> dict:
    """Query ``index`` of the floor: full-size phone image (3024, 4032, 3) uint8, its internal
    render (rgb, xyz, depth at query_render_size) and the coarse 3D points for overlaps."""
    knobs = scene.preset
    T = scene.query_poses()[index]
    w, h = knobs["query_render_size"]
    cam = scale_camera(query_camera(), w / QUERY_SIZE[0], h / QUERY_SIZE[1])
    out = _render(scene, cam, T, moved=True)
    rng = _rng(scene.seed, scene.name, "query-look", index)
    look = np.rint(_phone_look(out["rgb"], rng, knobs)).astype(np.uint8)
    full = cv2.resize(look, QUERY_SIZE, interpolation=cv2.INTER_LINEAR)  # pixel-corner aligned
    coarse = _render(scene, _coarse_query_camera(knobs), T, moved=True)
    return {"image": full, "render": out, "coarse_xyz": coarse["xyz"],
            "cam_from_world": T}


def _overlaps(points: np.ndarray, qidx: np.ndarray, n_total: np.ndarray, camera: dict,
              cam_from_world: np.ndarray, depth: np.ndarray, tol: float) -> np.ndarray:
    """Fraction of each query's coarse pixels whose point is seen by this cutout."""
    if len(points) == 0:
        return np.zeros(len(n_total))
    K = camera_matrix(camera)
    pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    front = z > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ K.T)[:, :2] / z[:, None] - 0.5
    uv = np.where(front[:, None], uv, -10)
    ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside = front & (ui >= 0) & (ui < camera["width"]) & (vi >= 0) & (vi < camera["height"])
    dist = np.linalg.norm(pc, axis=1)
    ok = np.zeros(len(points), bool)
    ok[inside] = np.abs(depth[vi[inside], ui[inside]] - dist[inside]) <= tol * dist[inside]
    return np.bincount(qidx[ok], minlength=len(n_total)) / n_total


def query_points(scene: Scene, index: int) -> tuple[np.ndarray, int]:
    """The ground-truth 3D points (P, 3) of query ``index``'s coarse overlap grid (its pixels that hit something,
    in the query-time world) and the grid's pixel count: what query_overlaps.txt measures a view against."""
    xyz = _render(scene, _coarse_query_camera(scene.preset), scene.query_poses()[index], moved=True)["xyz"]
    xyz = xyz.reshape(-1, 3)
    return xyz[np.isfinite(xyz).all(1)], len(xyz)


def view_overlap(scene: Scene, points: np.ndarray, n_total: int, camera: dict, cam_from_world: np.ndarray,
                 tol: float) -> float:
    """The share of a query's n_total coarse pixels whose points (P, 3) any view sees, for a view that has no
    cutout (a virtual view): points inside its image whose ray from its centre, cast in the scan-time world, first
    hits them (within ``tol`` of their distance). query_overlaps.txt reads the cutout's rendered depth at the
    nearest pixel instead; both agree but at depth edges (tests/test_bench_va.py measures it on real cutouts)."""
    if len(points) == 0:
        return 0.0
    pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    K = camera_matrix(camera)
    front = pc[:, 2] > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < camera["width"]) & (uv[:, 1] >= 0) & (uv[:, 1] < camera["height"])
    if not inside.any():
        return 0.0
    centre = camera_center(cam_from_world)
    d = points[inside] - centre
    dist = np.linalg.norm(d, axis=1)
    hit = scene.raycast(centre, d)["depth"]
    return float((np.abs(hit - dist) <= tol * dist).sum() / n_total)
