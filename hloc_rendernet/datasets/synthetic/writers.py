"""Writing the dataset in InLoc's layout: deterministic MAT and JPEG files (written atomically), the alignment
files, what a real scanner adds to an exact cutout, each floor's queries, cutouts and overlaps (with a resume
cache), and the ScanNet-layout sequences."""

from __future__ import annotations

import concurrent.futures
import contextlib
import io as _io
import os
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import scipy.io
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from ... import logger
from ...geometry import camera_matrix, invert_pose, make_camera, pose_matrix
from .cameras import (_overlaps, _phone_look, _query_pose, _render, camera_rays, cutout_camera, cutout_name,
                      cutout_pose, render_query)
from .layout import FLOOR_STYLES, _build_scene
from .presets import BUILDING, CUTOUT_PITCHES, CUTOUT_YAWS, QUERY_DIR, XYZ_QUANT, _rng
from .scene import Scene

_MAT_HEADER = b"MATLAB 5.0 MAT-file, Platform: posix, Created by: hloc_rendernet.datasets.synthetic"
RESUME_DIR = ".synthetic-resume"  # per-item by-products of an unfinished run (removed when complete)
SCANNET_INTRINSICS = ("intrinsic_color.txt", "intrinsic_depth.txt", "extrinsic_color.txt", "extrinsic_depth.txt")


class _FastZlib:
    """zlib with level 1 for scipy's MAT writer (5x faster than its default level)."""

    def __getattr__(self, name):
        return getattr(zlib, name)

    @staticmethod
    def compress(data, level=1):
        return zlib.compress(data, 1)


@contextlib.contextmanager
def _fast_mat_compression():
    """Let scipy's MAT writer use zlib level 1 (5x faster than its default) meanwhile."""
    try:
        import scipy.io.matlab._mio5 as mio5
    except ImportError:  # pragma: no cover - scipy reorganised: keep its default level
        yield
        return
    old = getattr(mio5, "zlib", None)
    if old is not zlib:
        yield
        return
    mio5.zlib = _FastZlib()
    try:
        yield
    finally:
        mio5.zlib = old


def _replace_atomically(path: Path, data: bytes):
    """Write data under a temporary name, then rename: a killed run never leaves half a file under path."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def savemat_deterministic(path: Path, data: dict):
    """scipy.io.savemat (compressed) with a fixed header text, so files are byte-identical."""
    buf = _io.BytesIO()
    scipy.io.savemat(buf, data, do_compression=True)
    raw = bytearray(buf.getvalue())
    raw[:116] = _MAT_HEADER[:116].ljust(116, b" ")
    _replace_atomically(Path(path), bytes(raw))


def _write_image(path: Path, image: np.ndarray, params=()):
    """cv2's encoder chosen by path's suffix, written atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(path.suffix, np.ascontiguousarray(image), list(params))
    if not ok:
        raise OSError(f"Could not encode {path}")
    _replace_atomically(path, buf.tobytes())


def _write_jpg(path: Path, rgb: np.ndarray, quality: int):
    _write_image(path, rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])


def _write_cutout(path: Path, rgb: np.ndarray, xyz_scan: np.ndarray, quality: int):
    _write_jpg(path, rgb, quality)
    savemat_deterministic(Path(str(path) + ".mat"), {"XYZcut": xyz_scan, "RGBcut": rgb})


def _fmt_matrix(T) -> list[str]:
    return [" ".join(f"{x:.12f}" for x in row) for row in np.asarray(T)]


def alignment_text(scan_id: str, world_from_scan: np.ndarray) -> str:
    """InLoc's DUC_trans_XXX.txt: P_after_GICP on lines 8..11 (0-based 7..10)."""
    lines = [f"{BUILDING}_trans_{scan_id}.txt", "After general icp:"] + _fmt_matrix(np.eye(4)) \
        + ["P_after_GICP:"] + _fmt_matrix(world_from_scan)
    return "\n".join(lines) + "\n"


def registered_alignment(world_from_scan: np.ndarray, knobs: dict, seed: int, floor: str, scan_id: str) -> np.ndarray:
    """P_after_GICP as a real registration gives it: the true world_from_scan composed with a rigid error in the
    scan's own frame (``registration_error`` = (translation std in m, rotation std in degrees), per axis), so that
    world = P_after_GICP @ XYZcut is off by that error while the queries' ground truth stays exact."""
    t_std, r_std = knobs["registration_error"]
    if t_std == 0 and r_std == 0:
        return world_from_scan
    rng = _rng(seed, floor, "registration", scan_id)
    R = Rotation.from_rotvec(rng.normal(0.0, np.radians(r_std), 3)).as_matrix()
    return world_from_scan @ pose_matrix(R, rng.normal(0.0, t_std, 3))


def scan_measurement(rgb: np.ndarray, xyz_scan: np.ndarray, knobs: dict, seed: int, floor: str, scan_id: str,
                     yaw: int, pitch: int) -> tuple[np.ndarray, np.ndarray]:
    """What a real scanner adds to an exact cutout: rgb (H, W, 3) uint8 gets the scan's exposure and white
    balance (``scan_exposure``, ``scan_white_balance``: one draw per scan, as a scanner's camera sets them per
    station); xyz_scan (H, W, 3) float64 (NaN where no hit) gets range noise (``depth_noise`` = (absolute m,
    relative) std along the ray) and missing returns (NaN): beyond ``scan_max_range`` m, on dark surfaces
    (``missing_dark`` = (luma threshold of the exact render, drop probability)) and at random
    (``missing_random``). Returns the new (rgb, xyz_scan); with every knob off, the inputs unchanged."""
    gain_range, wb_std = knobs["scan_exposure"], knobs["scan_white_balance"]
    if tuple(gain_range) != (1.0, 1.0) or wb_std:
        look = _rng(seed, floor, "scan-look", scan_id)
        gain = np.exp(look.uniform(*np.log(gain_range)))
        wb = np.exp(look.normal(0.0, wb_std, 3))
        lin = (rgb.astype(np.float32) / 255) ** 2.2 * np.float32(gain) * wb.astype(np.float32)
        out_rgb = np.rint(np.clip(lin, 0, 1) ** np.float32(1 / 2.2) * 255).astype(np.uint8)
    else:
        out_rgb = rgb
    abs_std, rel_std = knobs["depth_noise"]
    max_range, (dark_luma, dark_prob) = knobs["scan_max_range"], knobs["missing_dark"]
    p_random = knobs["missing_random"]
    if not (abs_std or rel_std or max_range or dark_prob or p_random):
        return out_rgb, xyz_scan
    rng = _rng(seed, floor, "scan-depth", scan_id, yaw, pitch)
    dist = np.linalg.norm(xyz_scan, axis=-1)
    xyz = xyz_scan
    if abs_std or rel_std:
        noisy = dist + rng.standard_normal(dist.shape) * np.hypot(abs_std, rel_std * dist)
        with np.errstate(invalid="ignore", divide="ignore"):
            xyz = xyz_scan * (np.maximum(noisy, 1e-3) / dist)[..., None]
    missing = np.zeros(dist.shape, bool)
    if max_range:
        missing |= dist > max_range
    if dark_prob:
        luma = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        missing |= (luma < dark_luma) & (rng.random(dist.shape) < dark_prob)
    if p_random:
        missing |= rng.random(dist.shape) < p_random
    return out_rgb, np.where(missing[..., None], np.nan, xyz)


def _save_npz_atomically(path: Path, **arrays):
    buf = _io.BytesIO()
    np.savez(buf, **arrays)
    _replace_atomically(path, buf.getvalue())


def _pmap(fn, items, workers: int, desc: str, progress: bool = True):
    """fn over items in order, on a pool of threads (numpy, zlib and JPEG release the GIL).
    Each task's output depends only on its item, so the result does not depend on workers."""
    items = list(items)
    if workers <= 1:
        return [fn(x) for x in tqdm(items, desc=desc, leave=False, disable=not progress)]
    with concurrent.futures.ThreadPoolExecutor(workers) as ex:
        return list(tqdm(ex.map(fn, items), total=len(items), desc=desc, leave=False, disable=not progress))


def _generate_floor(scene: Scene, knobs: dict, root: Path, workers: int):
    floor = scene.name
    q = knobs["jpeg_quality"]
    t0 = time.perf_counter()
    poses_list = scene.query_poses()
    logger.info(f"{floor}: {len(poses_list)} query poses sampled in {time.perf_counter() - t0:.1f} s.")

    # Each query's and cutout's by-products go to a resume cache once its files are written, so that a killed
    # run resumes where it stopped (main removes the cache when the dataset is complete).
    cache = root / RESUME_DIR / floor
    cache.mkdir(parents=True, exist_ok=True)

    # Queries first, so the cutouts' overlaps can be computed as they are rendered.
    def do_query(i):
        done = cache / f"query-{i:04d}.npz"
        if done.exists():
            with np.load(done) as z:
                return z["xyz"], int(z["n"])
        out = render_query(scene, i)
        _write_jpg(root / QUERY_DIR / f"{floor}_IMG_{i + 1:04d}.JPG", out["image"], q)
        xyz = out["coarse_xyz"].reshape(-1, 3)
        xyz = xyz[np.isfinite(xyz).all(1)]
        _save_npz_atomically(done, xyz=xyz, n=len(out["coarse_xyz"].reshape(-1, 3)))
        return xyz, len(out["coarse_xyz"].reshape(-1, 3))

    (root / QUERY_DIR).mkdir(parents=True, exist_ok=True)
    results = _pmap(do_query, range(len(poses_list)), workers, f"{floor} queries")
    names = [f"{floor}_IMG_{i + 1:04d}.JPG" for i in range(len(poses_list))]
    query_names = [f"{QUERY_DIR}/{n}" for n in names]
    poses = dict(zip(names, poses_list))
    pts = np.concatenate([r[0] for r in results]) if results else np.zeros((0, 3))
    qidx = np.concatenate([np.full(len(r[0]), i) for i, r in enumerate(results)]).astype(np.int64) \
        if results else np.zeros(0, np.int64)
    n_total = np.array([r[1] for r in results], np.float64)

    cam = cutout_camera(knobs)
    align_dir = root / "database" / "alignments" / floor / "transformations"
    align_dir.mkdir(parents=True, exist_ok=True)
    for sid, T in scene.scans:
        P = registered_alignment(T, knobs, scene.seed, floor, sid)
        (align_dir / f"{BUILDING}_trans_{sid}.txt").write_text(alignment_text(sid, P))
        (root / "database" / "cutouts" / floor / sid).mkdir(parents=True, exist_ok=True)
    jobs = [(sid, T, yaw, pitch) for sid, T in scene.scans for yaw in CUTOUT_YAWS for pitch in CUTOUT_PITCHES]

    def do_cutout(job):
        sid, T, yaw, pitch = job
        name = cutout_name(floor, sid, yaw, pitch)
        done = cache / f"cutout-{sid}_{yaw}_{pitch}.npy"
        if done.exists():
            return name, np.load(done)
        pose = cutout_pose(T, yaw, pitch)
        out = _render(scene, cam, pose, moved=False)
        S = invert_pose(T)
        xyz = out["xyz"] @ S[:3, :3].T + S[:3, 3]
        rgb, xyz = scan_measurement(out["rgb"], xyz, knobs, scene.seed, floor, sid, yaw, pitch)
        xyz = np.round(xyz / XYZ_QUANT) * XYZ_QUANT
        _write_cutout(root / name, rgb, xyz, q)
        # overlaps with the exact depth: query_overlaps.txt is the ground truth of what the cutout sees
        ov = _overlaps(pts, qidx, n_total, cam, pose, out["depth"], knobs["overlap_depth_tol"])
        buf = _io.BytesIO()
        np.save(buf, ov)
        _replace_atomically(done, buf.getvalue())
        return name, ov

    overlaps = _pmap(do_cutout, jobs, workers, f"{floor} cutouts")
    lines = []
    for qi, qname in enumerate(query_names):
        mine = [(round(float(ov[qi]), 4), name) for name, ov in overlaps if ov[qi] >= knobs["overlap_min"]]
        lines += [f"{qname} {n} {v:.4f}" for v, n in sorted(mine, key=lambda x: (-x[0], x[1]))]
    return query_names, poses, lines


def _scannet_walk(scene: Scene, knobs: dict, rng) -> list[np.ndarray]:
    """Smooth camera walk through the rooms: cam_from_world poses, ~scannet_step apart."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    res, clear = 0.1, 0.35
    lo, hi, _, _ = scene.boxes()
    keep = (hi[:, 2] > 0.3) & (lo[:, 2] < 2.0)
    lo, hi = lo[keep], hi[keep]
    xs0 = min(r["interior"][0] for r in scene.rooms)
    ys0 = min(r["interior"][1] for r in scene.rooms)
    xs1 = max(r["interior"][2] for r in scene.rooms)
    ys1 = max(r["interior"][3] for r in scene.rooms)
    gx, gy = np.meshgrid(np.arange(xs0, xs1, res), np.arange(ys0, ys1, res))
    P = np.stack([gx.ravel(), gy.ravel()], 1)
    inside = np.zeros(len(P), bool)
    for r in scene.rooms:  # grid rectangles (they meet in the door gaps); walls are boxes below
        x0, y0, x1, y1 = r["rect"]
        inside |= (P[:, 0] > x0) & (P[:, 0] < x1) & (P[:, 1] > y0) & (P[:, 1] < y1)
    for i in range(0, len(P), 4096):
        p = P[i:i + 4096, None]
        d = np.sqrt((np.maximum(np.maximum(lo[None, :, :2] - p, p - hi[None, :, :2]), 0) ** 2).sum(-1)).min(1)
        inside[i:i + 4096] &= d >= clear
    H, W = gx.shape
    free = inside.reshape(H, W)
    ids = -np.ones((H, W), np.int64)
    ids[free] = np.arange(free.sum())
    rows, cols, wts = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        xa = slice(max(0, -dx), W - max(0, dx))
        xb = slice(max(0, dx), W + min(0, dx))
        a, b = ids[0:H - dy, xa], ids[dy:H, xb]
        m = (a >= 0) & (b >= 0)
        rows.append(a[m])
        cols.append(b[m])
        wts.append(np.full(m.sum(), res * np.hypot(dx, dy)))
    n_free = int(free.sum())
    G = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n_free, n_free)).tocsr()
    pts = P[inside]
    room_of = np.array([scene.room_at(p) for p in pts])
    need = knobs["scannet_frames"] * knobs["scannet_step"] + 2.0
    cur = int(rng.integers(n_free))
    path = [pts[cur]]
    length, guard = 0.0, 0
    while length < need and guard < 50:
        guard += 1
        dist, pred = dijkstra(G, directed=False, indices=cur, return_predecessors=True)
        other = np.flatnonzero(np.isfinite(dist) & (room_of != room_of[cur]) & (dist > 2.0))
        if other.size == 0:
            other = np.flatnonzero(np.isfinite(dist) & (dist > 1.0))
        if other.size == 0:
            break
        nxt = int(other[rng.integers(other.size)])
        seq = [nxt]
        while seq[-1] != cur:
            seq.append(pred[seq[-1]])
        path += [pts[j] for j in seq[::-1][1:]]
        length += dist[nxt]
        cur = nxt
    path = np.array(path)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    fine = np.arange(0, s[-1], 0.05)
    xy = np.stack([np.interp(fine, s, path[:, 0]), np.interp(fine, s, path[:, 1])], 1)
    xy = gaussian_filter1d(xy, 8, axis=0, mode="nearest")
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    heading = np.unwrap(np.arctan2(*np.gradient(gaussian_filter1d(xy, 16, axis=0, mode="nearest"), axis=0).T[::-1]))
    ph = rng.uniform(0, 2 * np.pi, 4)
    n = knobs["scannet_frames"]
    si = np.minimum(np.arange(n) * knobs["scannet_step"], s[-1])
    x, y = np.interp(si, s, xy[:, 0]), np.interp(si, s, xy[:, 1])
    z = 1.45 + 0.1 * np.sin(2 * np.pi * si / 6 + ph[2])
    head = np.degrees(np.interp(si, s, heading))
    # Look where the room is open: among yaws within 60 degrees of the walking direction,
    # the one with the largest mean free distance over a 50-degree fan, then smoothed.
    offsets = np.arange(-60, 61, 10.0)
    fan = np.arange(-25, 26, 12.5)
    ang = np.radians(head[:, None, None] + offsets[None, :, None] + fan[None, None, :])
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1).reshape(-1, 3)
    orig = np.repeat(np.stack([x, y, z], 1), len(offsets) * len(fan), axis=0)
    free = np.minimum(scene.raycast(orig, dirs)["depth"], 8.0).reshape(n, len(offsets), len(fan)).mean(-1)
    free -= 0.01 * np.abs(offsets)[None]  # prefer looking ahead when equally open
    yaw = head + offsets[free.argmax(1)]
    yaw = gaussian_filter1d(np.unwrap(np.radians(yaw)), 1.5, mode="nearest")
    yaw = np.degrees(yaw) + 10 * np.sin(2 * np.pi * si / 7 + ph[0])
    pitch = -6 + 8 * np.sin(2 * np.pi * si / 5 + ph[1])
    roll = 2 * np.sin(2 * np.pi * si / 4 + ph[3])
    return [_query_pose((x[i], y[i], z[i]), yaw[i], pitch[i], roll[i]) for i in range(n)]


def _k4(camera) -> str:
    """ScanNet's 4 x 4 intrinsics, principal point in pixel indices (OpenCV) as ScanNet stores it."""
    K = np.eye(4)
    K[:3, :3] = camera_matrix(camera)
    K[:2, 2] -= 0.5
    return "\n".join(_fmt_matrix(K)) + "\n"


def _write_scannet_scene(scene: Scene, knobs: dict, seed: int, stream: str, name: str, base: Path, workers: int,
                         progress: bool = True):
    """One ScanNet-layout sequence ``name`` into the scene folder ``base``: a walk through ``scene`` (its draws from
    the streams (seed, stream, name, ...)), its intrinsics, and per frame color/i.jpg, depth/i.png and pose/i.txt.
    A frame whose pose file (written last) exists is complete and is not rendered again."""
    poses = _scannet_walk(scene, knobs, _rng(seed, stream, name, "walk"))
    for sub in ("color", "depth", "pose", "intrinsic"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    cw, ch = knobs["scannet_color_size"]
    dw, dh = knobs["scannet_depth_size"]
    cam_c = make_camera(cw, ch, 0.9 * cw)
    cam_d = make_camera(dw, dh, 0.9 * dw)
    eye = "\n".join(_fmt_matrix(np.eye(4))) + "\n"
    for file, text in zip(SCANNET_INTRINSICS, (_k4(cam_c), _k4(cam_d), eye, eye)):
        _replace_atomically(base / "intrinsic" / file, text.encode())
    look = {**knobs, "exposure": (0.85, 1.15), "white_balance": 0.03, "gamma": (0.95, 1.05),
            "noise_sigma": 1.5, "blur_sigma": 0.4, "vignetting": 0.1}

    def do_frame(i):
        T = poses[i]
        if (base / "pose" / f"{i}.txt").exists():  # written last: the frame is complete
            return
        col = _render(scene, cam_c, T)
        rgb = np.rint(_phone_look(col["rgb"], _rng(seed, stream, name, "look", i), look)).astype(np.uint8)
        dep = _render(scene, cam_d, T)
        _, dirs = camera_rays(cam_d, T)
        zdir = (dirs @ T[:3, :3].T)[:, 2].reshape(dh, dw)
        z = dep["depth"] * zdir
        z_mm = np.where(np.isfinite(z), np.clip(np.round(z * 1000), 0, 65535), 0).astype(np.uint16)
        _write_jpg(base / "color" / f"{i}.jpg", rgb, knobs["jpeg_quality"])
        _write_image(base / "depth" / f"{i}.png", z_mm)
        _replace_atomically(base / "pose" / f"{i}.txt", ("\n".join(_fmt_matrix(invert_pose(T))) + "\n").encode())

    _pmap(do_frame, range(len(poses)), workers, f"{stream} {name}", progress)


def scene_name(k: int) -> str:
    """The ScanNet folder name of scene k (every preset's sequences)."""
    return f"scene{k:04d}_00"


def _generate_scannet(knobs: dict, seed: int, root: Path, workers: int):
    """The InLoc-layout presets' training sequences: scene k walks through a building of the floor style
    ``FLOOR_STYLES`` alternates, drawn from the streams (seed, "scannet-sceneXXXX_00", ...)."""
    styles = list(FLOOR_STYLES)
    for k in range(knobs["scannet_scenes"]):
        name = scene_name(k)
        style = {**FLOOR_STYLES[styles[k % 2]], "offset": (0.0, 0.0, 0.0)}
        scene = _build_scene(knobs, seed, f"scannet-{name}", style, knobs["scannet_rooms"])
        _write_scannet_scene(scene, knobs, seed, "scannet", name, root / "scannet" / name, workers)
