"""A floor's geometry and its exact ray casting: axis-aligned boxes in the scans' world and in the queries'
(furniture moved), slab tests with frustum culling per bundle of rays, and the texturing and shading of the
hits."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .cameras import _sample_query_poses
from .presets import FACE_NORMALS, FACE_U_AXIS, FACE_U_SIGN, FACE_V_AXIS, FACE_V_SIGN
from .textures import _bomb, texture_pool

# Shading: ambient + a fixed directional light + point lights at the ceiling (soft falloff).
AMBIENT = 0.45
K_DIR = 0.15
LIGHT_DIR = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
K_POINT = 0.65
R_POINT = 3.0
SKY = np.array([0.93, 0.95, 1.0], np.float32)

_BIN_DEG = 3.0          # smallest angular bin of rays for frustum culling (degrees)
_BIN_RAYS = 2000        # target rays per bin
_BIN_AREA = 60.0 * 47.0  # solid angle of a typical view (deg^2), to size the bins
_PAIR_BUDGET = 1 << 17  # rays x boxes per slab-test chunk (bounded memory)


@dataclass
class Scene:
    """One floor (or ScanNet building): boxes, materials, lights, scans.

    Box arrays (M boxes): ``lo``/``hi`` (M, 3) corners, ``mat`` (M, 6) material of each face,
    ``active`` (M,) bool, for the world of the scans; the ``*_moved`` versions describe the
    world at query time (some furniture moved, removed or added). ``item`` (M,) is the furniture
    item of a box (-1 for walls, slabs, posters).
    """

    name: str
    preset: dict
    seed: int
    style: dict
    height: float
    rooms: list
    walls: list
    lo: np.ndarray
    hi: np.ndarray
    mat: np.ndarray
    active: np.ndarray
    lo_moved: np.ndarray
    hi_moved: np.ndarray
    mat_moved: np.ndarray
    active_moved: np.ndarray
    item: np.ndarray
    kind: list
    materials: dict
    lights: np.ndarray        # (L, 3) point lights
    light_room: np.ndarray    # (L,) room lit by each light
    light_power: np.ndarray   # (L,)
    scans: list = field(default_factory=list)  # [(scan_id, world_from_scan 4 x 4)]
    _query_poses: list | None = field(default=None, repr=False)
    _room_grid: tuple | None = field(default=None, repr=False)

    def rooms_of(self, points: np.ndarray) -> np.ndarray:
        """Room index (N,) of points (N, >= 2) from their x, y (-1 outside every room)."""
        if self._room_grid is None:
            rects = np.array([r["rect"] for r in self.rooms])
            res = 0.05
            x0, y0 = rects[:, 0].min() - 1, rects[:, 1].min() - 1
            W = int(np.ceil((rects[:, 2].max() + 1 - x0) / res))
            H = int(np.ceil((rects[:, 3].max() + 1 - y0) / res))
            grid = np.full((H, W), -1, np.int16)
            xc = x0 + (np.arange(W) + 0.5) * res
            yc = y0 + (np.arange(H) + 0.5) * res
            for i, (a, b, c, d) in enumerate(rects):
                grid[np.ix_((yc >= b) & (yc <= d), (xc >= a) & (xc <= c))] = i
            self._room_grid = (grid, x0, y0, res)
        grid, x0, y0, res = self._room_grid
        ix = np.floor((points[:, 0] - x0) / res).astype(np.int64)
        iy = np.floor((points[:, 1] - y0) / res).astype(np.int64)
        ok = (ix >= 0) & (ix < grid.shape[1]) & (iy >= 0) & (iy < grid.shape[0])
        out = np.full(len(points), -1, np.int64)
        out[ok] = grid[iy[ok], ix[ok]]
        return out

    # ---- geometry -----------------------------------------------------------------
    def boxes(self, moved: bool = False):
        """(lo, hi, mat, ids) of the active boxes of the scan-time (or query-time) world."""
        if moved:
            act = np.flatnonzero(self.active_moved)
            return self.lo_moved[act], self.hi_moved[act], self.mat_moved[act], act
        act = np.flatnonzero(self.active)
        return self.lo[act], self.hi[act], self.mat[act], act

    def distance_to_boxes(self, points: np.ndarray, moved: bool = False) -> np.ndarray:
        """Euclidean distance (N,) from points (N, 3) to the nearest active box."""
        lo, hi, _, _ = self.boxes(moved)
        points = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.full(len(points), np.inf)
        for i in range(0, len(points), 4096):
            p = points[i:i + 4096, None, :]
            d = np.maximum(np.maximum(lo[None] - p, p - hi[None]), 0)
            out[i:i + 4096] = np.sqrt((d ** 2).sum(-1)).min(1)
        return out

    def raycast(self, origins: np.ndarray, dirs: np.ndarray, moved: bool = False,
                pixel_angle: float = 0.0, bundles: np.ndarray | None = None) -> dict:
        """Exact ray casting against the boxes.

        origins: (N, 3) or (3,); dirs: (N, 3), any length. pixel_angle: angular size of a
        pixel (radians), used to pick texture mip levels (0: finest level). bundles: optional
        (N,) ints grouping rays of similar directions (e.g. image tiles) for frustum culling;
        by default rays are grouped by angular bins. Neither changes the result.
        Returns depth (N,) Euclidean distance (inf where nothing is hit), points (N, 3) world
        (NaN where no hit), colors (N, 3) uint8, box_id (N,) index into the scene's box arrays
        (-1 where no hit), face (N,) 0..5 (-x, +x, -y, +y, -z, +z; -1 where no hit) and
        material (N,) (-1 where no hit).
        """
        dirs = np.asarray(dirs, np.float64).reshape(-1, 3)
        origins = np.broadcast_to(np.asarray(origins, np.float64).reshape(-1, 3), dirs.shape)
        d = dirs / np.sqrt(np.einsum("ij,ij->i", dirs, dirs))[:, None]
        lo, hi, mat, ids = self.boxes(moved)
        n = len(d)
        t = np.full(n, np.inf)
        k = np.full(n, -1, np.int64)
        axis = np.zeros(n, np.int64)
        if n and (origins.strides[0] == 0 or np.all(origins == origins[0])):
            groups = [(origins[0], None)]
        else:
            uniq, inv = np.unique(origins, axis=0, return_inverse=True)
            inv = inv.reshape(-1)
            if len(uniq) <= 256:
                order = np.argsort(inv, kind="stable")
                splits = np.flatnonzero(np.diff(inv[order])) + 1
                groups = [(uniq[inv[g[0]]], g) for g in np.split(order, splits)]
            else:
                groups = None
        if groups is None:
            for s in range(0, n, 4096):
                sl = slice(s, s + 4096)
                t[sl], k[sl], axis[sl] = _cast_brute(origins[sl], d[sl], lo, hi)
        else:
            for o, idx in groups:
                if idx is None:
                    t, k, axis = _cast_from(o, d, lo, hi, bundles)
                else:
                    t[idx], k[idx], axis[idx] = _cast_from(o, d[idx], lo, hi,
                                                           None if bundles is None else bundles[idx])
        hit = np.flatnonzero(k >= 0)
        miss = np.flatnonzero(k < 0)
        kh, ah, th = k[hit], axis[hit], t[hit]
        dh = d[hit]
        ar = np.arange(len(hit))
        oh = origins[0] if groups is not None and len(groups) == 1 else origins[hit]
        ph = oh + th[:, None] * dh
        neg = dh[ar, ah] < 0
        # Snap the coordinate of the entry face exactly onto its plane.
        ph[ar, ah] = np.where(neg, hi[kh, ah], lo[kh, ah])
        fh = 2 * ah + neg
        points = np.full((n, 3), np.nan)
        points[hit] = ph
        face = np.full(n, -1, np.int64)
        face[hit] = fh
        box_id = np.full(n, -1, np.int64)
        box_id[hit] = ids[kh]
        material = np.full(n, -1, np.int64)
        mh = mat[kh, fh]
        material[hit] = mh
        colors = np.empty((n, 3), np.float32)
        colors[miss] = SKY * (0.92 + 0.08 * np.clip(d[miss, 2:3], -1, 1)).astype(np.float32)
        if len(hit):
            colors[hit] = self._colorize(ph, fh, mh, dh, th, pixel_angle)
        np.clip(colors, 0, 1, out=colors)
        colors *= 255
        return {"depth": t, "points": points, "colors": np.rint(colors).astype(np.uint8),
                "box_id": box_id, "face": face, "material": material}

    def _colorize(self, p, face, mat, d, t, pixel_angle) -> np.ndarray:
        m = self.materials
        pool = texture_pool()
        ar = np.arange(len(p))
        u = FACE_U_SIGN[face] * p[ar, FACE_U_AXIS[face]]
        v = FACE_V_SIGN[face] * p[ar, FACE_V_AXIS[face]]
        sc = m["scale"][mat]
        s = u * sc[:, 0] + m["offset"][mat, 0]
        tt = v * sc[:, 1] + m["offset"][mat, 1]
        s, tt = _bomb(s, tt, mat, m["bombed"][mat])
        cosi = np.maximum(np.abs(d[ar, face // 2]), 0.25)
        footprint = t * pixel_angle / cosi * sc.max(1)
        level = np.log2(np.maximum(footprint, 1.0))
        albedo = pool.sample(m["tex"][mat], s, tt, level) * m["tint"][mat]
        return albedo * self._shading(p, face)[:, None]

    def _shading(self, p, face) -> np.ndarray:
        """Ambient + directional light + the point lights of the room the face looks into."""
        axis = face // 2
        sign = np.where(face % 2 == 1, 1.0, -1.0).astype(np.float32)
        shade = (AMBIENT + K_DIR * np.clip(FACE_NORMALS @ LIGHT_DIR, 0, None)).astype(np.float32)[face]
        room = self.rooms_of(p + 0.08 * FACE_NORMALS[face])
        order = np.argsort(room, kind="stable")
        rs = room[order]
        p32 = p[order].astype(np.float32)
        ax_s, sign_s = axis[order], sign[order]
        starts = np.concatenate([[0], np.flatnonzero(rs[1:] != rs[:-1]) + 1, [len(rs)]])
        out = np.zeros(len(p), np.float32)
        for s0, s1 in zip(starts[:-1], starts[1:]):
            r = rs[s0]
            if r < 0 or s1 <= s0:
                continue
            q = p32[s0:s1]
            p_n = q[np.arange(s1 - s0), ax_s[s0:s1]]
            acc = np.zeros(s1 - s0, np.float32)
            for li in np.flatnonzero(self.light_room == r):
                light = self.lights[li].astype(np.float32)
                dl = light[None] - q
                d2 = np.einsum("ij,ij->i", dl, dl) + np.float32(1e-9)
                along = np.maximum((light[ax_s[s0:s1]] - p_n) * sign_s[s0:s1], 0)
                acc += np.float32(K_POINT * self.light_power[li]) * along / (
                    np.sqrt(d2) * (1 + d2 / np.float32(R_POINT ** 2)))
            out[s0:s1] = acc
        shade[order] += out
        return shade

    # ---- database and queries -----------------------------------------------------------
    def query_poses(self) -> list[np.ndarray]:
        """The floor's query poses (cam_from_world 4 x 4), sampled once, deterministically."""
        if self._query_poses is None:
            self._query_poses = _sample_query_poses(self)
        return self._query_poses

    def room_at(self, xy) -> int:
        """Index of the room whose grid rectangle contains xy, -1 outside."""
        for i, r in enumerate(self.rooms):
            x0, y0, x1, y1 = r["rect"]
            if x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1:
                return i
        return -1


def _cast_brute(origins, d, lo, hi):
    """Slab test of rays with their own origins against all boxes (float64)."""
    ds = np.where(np.abs(d) < 1e-12, np.copysign(1e-12, d), d)
    t1 = (lo[None] - origins[:, None]) / ds[:, None]
    t2 = (hi[None] - origins[:, None]) / ds[:, None]
    tmin = np.minimum(t1, t2)
    tn = tmin.max(2)
    tf = np.maximum(t1, t2).min(2)
    tn[(tn > tf) | (tn <= 1e-6)] = np.inf
    k = tn.argmin(1)
    t = tn[np.arange(len(d)), k]
    axis = tmin[np.arange(len(d)), k].argmax(1)
    k[~np.isfinite(t)] = -1
    return t, k, axis


def _frustum_keep(Ds, starts, lo_r, hi_r) -> np.ndarray:
    """(B, M) bool: boxes (relative to the common origin) that may intersect the pyramid
    around each bundle of rays Ds[starts[b]:starts[b + 1]] (conservative, 1 mm margin)."""
    B = len(starts)
    counts = np.diff(np.append(starts, len(Ds)))
    ax = np.add.reduceat(Ds, starts, axis=0)
    ax /= np.sqrt((ax ** 2).sum(1))[:, None]
    e1 = np.where((np.abs(ax[:, 2]) < 0.9)[:, None],  # ax x z, or ax x x near the poles
                  np.stack([ax[:, 1], -ax[:, 0], np.zeros(B)], 1),
                  np.stack([np.zeros(B), ax[:, 2], -ax[:, 1]], 1))
    e1 /= np.sqrt((e1 ** 2).sum(1))[:, None]
    e2 = np.cross(ax, e1)
    ray_ax, ray_e1, ray_e2 = (np.repeat(v, counts, axis=0) for v in (ax, e1, e2))
    dz = np.einsum("ij,ij->i", Ds, ray_ax)
    safe = np.maximum(dz, 1e-3)
    a = np.einsum("ij,ij->i", Ds, ray_e1) / safe
    b = np.einsum("ij,ij->i", Ds, ray_e2) / safe
    planes = np.stack([e1 - np.minimum.reduceat(a, starts)[:, None] * ax,
                       -e1 + np.maximum.reduceat(a, starts)[:, None] * ax,
                       e2 - np.minimum.reduceat(b, starts)[:, None] * ax,
                       -e2 + np.maximum.reduceat(b, starts)[:, None] * ax], 1)  # (B, 4, 3)
    keep = np.empty((B, len(lo_r)), bool)
    for i in range(0, B, 64):
        P = planes[i:i + 64, :, None, :]
        m = np.maximum(P * lo_r, P * hi_r).sum(-1)  # max over the box corners of n . x
        keep[i:i + 64] = (m >= -1e-3 * np.sqrt((P ** 2).sum(-1))).all(1)
    keep[np.minimum.reduceat(dz, starts) < 0.3] = True  # too wide a bundle: no culling
    return keep


def _slab_octant(D32, near, far):
    """Index of the nearest box hit (-1: none) by rays D32 (n, 3) from the origin, all with
    the same direction signs, against boxes whose near / far planes are near, far (K, 3)."""
    # A zero component counts as negative, as in the octant key (D > 0): same sign as near/far.
    inv = 1.0 / np.where(np.abs(D32) < 1e-12, np.where(D32 > 0, np.float32(1e-12), np.float32(-1e-12)), D32)
    tn = np.multiply.outer(inv[:, 0], near[:, 0])
    tf = np.multiply.outer(inv[:, 0], far[:, 0])
    for a in (1, 2):
        np.maximum(tn, np.multiply.outer(inv[:, a], near[:, a]), out=tn)
        np.minimum(tf, np.multiply.outer(inv[:, a], far[:, a]), out=tf)
    tn[(tn > tf) | (tn <= 1e-5)] = np.inf
    k = tn.argmin(1)
    k[~np.isfinite(tn[np.arange(len(D32)), k])] = -1
    return k


def _cast_from(o, D, lo, hi, bundles=None):
    """Rays D (n, 3) (unit) from one origin o: frustum culling per bundle, then slab tests.

    Returns distance (n,) (inf: no hit), index of the box hit (n,) (-1: none), entry axis (n,).
    """
    lo_r, hi_r = lo - o, hi - o
    lo32, hi32 = lo_r.astype(np.float32), hi_r.astype(np.float32)
    n = len(D)
    if bundles is None:  # angular bins of about _BIN_RAYS rays for a camera-like bundle
        b = np.radians(np.clip(np.sqrt(_BIN_AREA * _BIN_RAYS / max(n, 1)), _BIN_DEG, 20.0))
        el = np.floor((np.arcsin(np.clip(D[:, 2], -1, 1)) + np.pi / 2) / b).astype(np.int64)
        az = np.floor((np.arctan2(D[:, 1], D[:, 0]) + np.pi) / b).astype(np.int64)
        bundles = el * 1000 + az
    octant = (D[:, 0] > 0) * 4 + (D[:, 1] > 0) * 2 + (D[:, 2] > 0)
    key = np.asarray(bundles, np.int64) * 8 + octant
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts = np.concatenate([[0], np.flatnonzero(ks[1:] != ks[:-1]) + 1])
    ends = np.append(starts[1:], n)
    Ds = D[order]
    keep = _frustum_keep(Ds, starts, lo_r, hi_r)
    Ds32 = Ds.astype(np.float32)
    ks_sorted = np.empty(n, np.int64)
    for bi, (s0, s1) in enumerate(zip(starts, ends)):
        cand = np.flatnonzero(keep[bi])
        if cand.size == 0:
            ks_sorted[s0:s1] = -1
            continue
        octb = ks[s0] & 7
        pos = np.array([(octb >> 2) & 1, (octb >> 1) & 1, octb & 1], bool)
        near = np.where(pos, lo32[cand], hi32[cand])
        far = np.where(pos, hi32[cand], lo32[cand])
        step = max(64, _PAIR_BUDGET // cand.size)
        for c0 in range(s0, s1, step):
            c1 = min(c0 + step, s1)
            kk = _slab_octant(Ds32[c0:c1], near, far)
            ks_sorted[c0:c1] = np.where(kk >= 0, cand[np.maximum(kk, 0)], -1)
    k = np.empty(n, np.int64)
    k[order] = ks_sorted
    # Exact (float64) distance to the chosen box.
    t = np.full(n, np.inf)
    axis = np.zeros(n, np.int64)
    sel = np.flatnonzero(k >= 0)
    if sel.size:
        Dh = D[sel]
        Dh = np.where(np.abs(Dh) < 1e-12, np.copysign(1e-12, Dh), Dh)
        t1 = lo_r[k[sel]] / Dh
        t2 = hi_r[k[sel]] / Dh
        tmin = np.minimum(t1, t2)
        axis[sel] = tmin.argmax(1)
        t[sel] = tmin.max(1)
    return t, k, axis

