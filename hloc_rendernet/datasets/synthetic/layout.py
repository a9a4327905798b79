"""Building generation: a floor's rooms along a corridor, its walls with doors and windows, materials,
furniture and posters, what changes at query time, its lights, and the positions of its scans
(:func:`build_floor`)."""

from __future__ import annotations

from functools import partial

import numpy as np

from ...geometry import pose_matrix
from .presets import FLOORS, SLAB_T, WALL_T, _knobs, _rng, per_floor
from .scene import Scene
from .textures import (DEFAULT_TEX_SCALE, FURNITURE_TEXTURES, POSTERS, TEX_SCALE, WALLPAPERS, _Materials, _pale,
                       _tint_for)

# Floor styles: DUC1 has large rooms, DUC2 narrow corridors and small rooms.
FLOOR_STYLES = {
    "DUC1": {"corridor_width": (2.4, 3.2), "room_width": (5.0, 8.0), "room_depth": (5.5, 8.0),
             "corridor_ext": (0.0, 2.0), "height": 3.0, "door_width": (1.2, 2.0),
             "door_height": 2.3, "room_door_prob": 0.5, "pillars": True,
             "offset": (0.0, 0.0, 0.0)},
    "DUC2": {"corridor_width": (1.7, 2.1), "room_width": (2.8, 4.2), "room_depth": (3.0, 4.5),
             "corridor_ext": (1.0, 4.0), "height": 2.7, "door_width": (0.9, 1.1),
             "door_height": 2.1, "room_door_prob": 0.3, "pillars": False,
             "offset": (100.0, 0.0, 0.0)},
}

def _layout(rng, style: dict, n_rooms: int):
    """Rooms (grid rectangles, world coordinates) along a corridor, and the wall segments
    between them."""
    cw = rng.uniform(*style["corridor_width"])
    ns = (n_rooms + 1) // 2
    nn = n_rooms - ns
    ws = rng.uniform(*style["room_width"], size=max(ns, 1))
    L = float(ws.sum())
    ds, dn = rng.uniform(*style["room_depth"], size=2)
    e0, e1 = rng.uniform(*style["corridor_ext"], size=2)
    r2 = lambda v: float(np.round(v, 2))  # noqa: E731
    rooms = [{"name": "corridor", "kind": "corridor", "rect": (r2(-e0), 0.0, r2(L + e1), r2(cw))}]
    xs = np.concatenate([[0], np.cumsum(ws)])
    for i in range(ns):
        rooms.append({"name": f"room{len(rooms):02d}", "kind": "room",
                      "rect": (r2(xs[i]), r2(-ds), r2(xs[i + 1]), 0.0)})
    if nn:
        wn = rng.uniform(*style["room_width"], size=nn)
        xn = np.concatenate([[0], np.cumsum(wn * L / wn.sum())])
        for i in range(nn):
            rooms.append({"name": f"room{len(rooms):02d}", "kind": "room",
                          "rect": (r2(xn[i]), r2(cw), r2(xn[i + 1]), r2(cw + dn))})
    ox, oy = np.asarray(style.get("offset", (0, 0, 0)), np.float64)[:2]
    for r in rooms:
        x0, y0, x1, y1 = r["rect"]
        x0, y0, x1, y1 = r2(x0 + ox), r2(y0 + oy), r2(x1 + ox), r2(y1 + oy)
        r["rect"] = (x0, y0, x1, y1)
        h = WALL_T / 2
        r["interior"] = (x0 + h, y0 + h, x1 - h, y1 - h)
    # Wall segments: sweep each grid line; each elementary interval knows the room on its
    # negative side (the line is that room's max edge) and on its positive side.
    walls = []
    for orient in (0, 1):  # 0: line y = c running along x; 1: line x = c running along y
        lines: dict[float, list] = {}
        for ri, r in enumerate(rooms):
            x0, y0, x1, y1 = r["rect"]
            if orient == 0:
                lines.setdefault(y0, []).append((x0, x1, "pos", ri))
                lines.setdefault(y1, []).append((x0, x1, "neg", ri))
            else:
                lines.setdefault(x0, []).append((y0, y1, "pos", ri))
                lines.setdefault(x1, []).append((y0, y1, "neg", ri))
        for c in sorted(lines):
            edges = lines[c]
            bps = sorted({e[0] for e in edges} | {e[1] for e in edges})
            for a, b in zip(bps[:-1], bps[1:]):
                mid = (a + b) / 2
                neg = [e[3] for e in edges if e[2] == "neg" and e[0] <= mid <= e[1]]
                pos = [e[3] for e in edges if e[2] == "pos" and e[0] <= mid <= e[1]]
                if neg or pos:
                    walls.append({"orient": orient, "c": c, "a": a, "b": b,
                                  "neg": neg[0] if neg else -1, "pos": pos[0] if pos else -1,
                                  "openings": []})
    return rooms, walls


def _add_openings(rng, walls, rooms, style, knobs, height):
    for w in walls:
        length = w["b"] - w["a"]
        if w["neg"] >= 0 and w["pos"] >= 0:
            kinds = {rooms[w["neg"]]["kind"], rooms[w["pos"]]["kind"]}
            n_doors = (1 + int(length > 7 and rng.random() < 0.5)) if "corridor" in kinds else \
                int(rng.random() < style["room_door_prob"])
            slots = np.linspace(w["a"], w["b"], n_doors + 1)
            for i in range(n_doors):
                sa, sb = slots[i] + 0.4, slots[i + 1] - 0.4
                dw = min(rng.uniform(*style["door_width"]), sb - sa)
                if dw < 0.8:
                    continue
                s0 = rng.uniform(sa, sb - dw)
                w["openings"].append((s0, s0 + dw, 0.0, style["door_height"], "door"))
        elif length >= 2.0 and rng.random() < knobs["window_prob"]:
            n_win = 1 + int(length > 6)
            slots = np.linspace(w["a"], w["b"], n_win + 1)
            for i in range(n_win):
                sa, sb = slots[i] + 0.5, slots[i + 1] - 0.5
                ww = rng.uniform(1.0, max(1.0, min(2.5, (sb - sa))))
                if sb - sa < 1.0:
                    continue
                s0 = rng.uniform(sa, sb - ww)
                w["openings"].append((s0, s0 + ww, rng.uniform(0.8, 1.0), min(height - 0.3, 2.3), "window"))


class _Builder:
    def __init__(self):
        self.lo, self.hi, self.mat, self.item, self.kind = [], [], [], [], []

    def add(self, lo, hi, mats, kind, item=-1) -> int:
        self.lo.append(np.asarray(lo, np.float64))
        self.hi.append(np.asarray(hi, np.float64))
        self.mat.append(np.broadcast_to(np.asarray(mats, np.int64), (6,)).copy())
        self.item.append(item)
        self.kind.append(kind)
        return len(self.lo) - 1


def _wall_boxes(bld: _Builder, walls, rooms, room_mats, outer_mat, height):
    h = WALL_T / 2
    for w in walls:
        o, c = w["orient"], w["c"]
        run, nrm = (0, 1) if o == 0 else (1, 0)
        mats = np.full(6, outer_mat)
        side_rooms = [w["neg"], w["pos"]]
        for side, ri in enumerate(side_rooms):  # face 2*nrm faces the neg room, 2*nrm+1 the pos room
            if ri >= 0:
                mats[2 * nrm + side] = room_mats[ri][2 * nrm + side]
        # Jambs, sills and lintels: the material of the wall face of the (first) room.
        inner_face = 2 * nrm + (0 if w["neg"] >= 0 else 1)
        for f in (2 * run, 2 * run + 1, 4, 5):
            mats[f] = mats[inner_face]

        def box(s0, s1, z0, z1):
            lo, hi = np.zeros(3), np.zeros(3)
            lo[run], hi[run] = s0, s1
            lo[nrm], hi[nrm] = c - h, c + h
            lo[2], hi[2] = z0, z1
            bld.add(lo, hi, mats, "wall")

        ops = sorted(w["openings"])
        start = w["a"] - h
        for s0, s1, z0, z1, _ in ops:
            if s0 > start:
                box(start, s0, 0.0, height)
            if z0 > 0:
                box(s0, s1, 0.0, z0)
            if z1 < height:
                box(s0, s1, z1, height)
            start = s1
        box(start, w["b"] + h, 0.0, height)


def _side_info(walls, ri, rooms):
    """Per room side (0: x-min, 1: x-max, 2: y-min, 3: y-max) the openings along it."""
    x0, y0, x1, y1 = rooms[ri]["rect"]
    sides = {0: [], 1: [], 2: [], 3: []}
    for w in walls:
        if w["orient"] == 1 and w["c"] == x0 and w["pos"] == ri:
            sides[0] += w["openings"]
        if w["orient"] == 1 and w["c"] == x1 and w["neg"] == ri:
            sides[1] += w["openings"]
        if w["orient"] == 0 and w["c"] == y0 and w["pos"] == ri:
            sides[2] += w["openings"]
        if w["orient"] == 0 and w["c"] == y1 and w["neg"] == ri:
            sides[3] += w["openings"]
    return sides


def _side_rect(interior, side, s0, s1, depth):
    """Footprint (x0, y0, x1, y1) of something against room side ``side`` spanning [s0, s1]."""
    ix0, iy0, ix1, iy1 = interior
    if side == 0:
        return (ix0, s0, ix0 + depth, s1)
    if side == 1:
        return (ix1 - depth, s0, ix1, s1)
    if side == 2:
        return (s0, iy0, s1, iy0 + depth)
    return (s0, iy1 - depth, s1, iy1)


def _rect_gap(a, b) -> float:
    """Separation between two rectangles (negative if they overlap)."""
    dx = max(a[0] - b[2], b[0] - a[2])
    dy = max(a[1] - b[3], b[1] - a[3])
    return max(dx, dy)


_ITEMS = {
    # name: (along_wall, (w range), (d range), (h range))
    "shelf": (True, (0.8, 2.0), (0.35, 0.5), (1.6, 2.2)),
    "cabinet": (True, (0.6, 1.6), (0.45, 0.6), (0.8, 1.2)),
    "desk": (True, (1.2, 1.8), (0.7, 0.8), (0.74, 0.76)),
    "table": (False, (1.2, 2.4), (0.8, 1.2), (0.72, 0.76)),
    "pillar": (False, (0.4, 0.6), (0.4, 0.6), (None, None)),
    "crate": (False, (0.4, 0.8), (0.4, 0.8), (0.3, 0.9)),
}


def _item_boxes(kind, fp, h, mat, front_mat, front_face, height):
    """Boxes [(lo, hi, mats(6))] of a furniture item with footprint fp."""
    x0, y0, x1, y1 = fp
    mats = np.full(6, mat)
    if kind in ("desk", "table"):
        top = 0.04
        out = [((x0, y0, h - top), (x1, y1, h), mats)]
        if (x1 - x0) >= (y1 - y0):
            out += [((x0, y0, 0), (x0 + 0.05, y1, h - top), mats), ((x1 - 0.05, y0, 0), (x1, y1, h - top), mats)]
        else:
            out += [((x0, y0, 0), (x1, y0 + 0.05, h - top), mats), ((x0, y1 - 0.05, 0), (x1, y1, h - top), mats)]
        return out
    if kind == "pillar":
        return [((x0, y0, 0), (x1, y1, height), mats)]
    if kind == "shelf" and front_mat is not None:
        mats = mats.copy()
        mats[front_face] = front_mat
    return [((x0, y0, 0), (x1, y1, h), mats)]


# Face of an along-wall item that faces into the room, per room side.
_FRONT_FACE = {0: 1, 1: 0, 2: 3, 3: 2}


def _new_wall(M: _Materials, rng_mat, knobs: dict) -> int:
    """A new wall material: bare plaster (``bare_wall_prob``) or a textured wallpaper / photo."""
    if rng_mat.random() < knobs["bare_wall_prob"]:
        return M.add("plaster", rng_mat.uniform(100, 200), _pale(rng_mat), False)
    tex = WALLPAPERS[int(rng_mat.integers(len(WALLPAPERS)))]
    return M.add(tex, rng_mat.uniform(*TEX_SCALE.get(tex, DEFAULT_TEX_SCALE)), _tint_for(rng_mat, tex), True)


def _new_floor(M: _Materials, rng_mat) -> int:
    """A new floor material: carpet, tiles, or textured concrete / wood."""
    r = rng_mat.random()
    if r < 0.45:
        return M.add("carpet", rng_mat.uniform(250, 400), _pale(rng_mat, (0.05, 0.3), (0.45, 0.8)), False)
    if r < 0.8:
        return M.add("floor_tiles", rng_mat.uniform(200, 300), _pale(rng_mat, (0.0, 0.2), (0.75, 1.0)), False)
    tex = ("concrete", "wood")[int(rng_mat.integers(2))]
    return M.add(tex, rng_mat.uniform(*TEX_SCALE[tex]), _tint_for(rng_mat, tex), True)


def _new_ceiling(M: _Materials, rng_mat) -> int:
    """A new ceiling material: ceiling tiles or plaster."""
    if rng_mat.random() < 0.7:
        return M.add("ceiling_tiles", rng_mat.uniform(180, 250), _pale(rng_mat, (0.0, 0.05), (0.95, 1.0)), False)
    return M.add("plaster", 150.0, _pale(rng_mat, (0.0, 0.05), (0.95, 1.0)), False)


def _new_furniture(M: _Materials, rng_mat) -> int:
    """A new furniture material (one of FURNITURE_TEXTURES)."""
    tex = FURNITURE_TEXTURES[int(rng_mat.integers(len(FURNITURE_TEXTURES)))]
    return M.add(tex, rng_mat.uniform(*TEX_SCALE.get(tex, DEFAULT_TEX_SCALE)), _tint_for(rng_mat, tex), True)


def _room_materials(M: _Materials, rng_mat, knobs: dict, rooms):
    """The outer wall material, and per room its 6 wall-face materials, its floor and its ceiling material:
    (outer_mat, room_mats [[6 ints]], floor_mats [int], ceil_mats [int])."""
    outer_mat = M.add("concrete", 150.0, np.full(3, 0.7), False)
    room_mats, floor_mats, ceil_mats = [], [], []
    for r in rooms:
        base = M.pick("wall", partial(_new_wall, M, rng_mat, knobs))
        mats = [base] * 6
        if rng_mat.random() < knobs["accent_wall_prob"]:
            mats[int(rng_mat.integers(4))] = M.pick("wall", partial(_new_wall, M, rng_mat, knobs))
        room_mats.append(mats)
        floor_mats.append(M.pick("floor", partial(_new_floor, M, rng_mat)))
        ceil_mats.append(M.pick("ceiling", partial(_new_ceiling, M, rng_mat)))
    return outer_mat, room_mats, floor_mats, ceil_mats


def _place_furniture(bld: _Builder, M: _Materials, rng_mat, rng_furn, knobs: dict, rooms, ri: int, sides: dict,
                     names: list, p: np.ndarray, items: list, height: float) -> list:
    """Furniture of room ``ri`` into bld, its items appended to ``items``; returns the placed footprints
    [(rect, gap, along, side, s0, s1, h)] that the posters avoid."""
    r = rooms[ri]
    interior = r["interior"]
    ix0, iy0, ix1, iy1 = interior
    area = (ix1 - ix0) * (iy1 - iy0)
    forbidden = []  # (rect, max_height_allowed)
    for side, ops in sides.items():
        for s0, s1, z0, z1, kind in ops:
            if kind == "door":
                forbidden.append((_side_rect(interior, side, s0 - 0.3, s1 + 0.3, 1.3), 0.0))
            else:
                forbidden.append((_side_rect(interior, side, s0, s1, 0.8), z0 - 0.05))
    placed = []  # (rect, gap, along, side, s0, s1, h)
    density = knobs["furniture_density"] * (0.5 if r["kind"] == "corridor" else 1.0)
    n_items = int(np.clip(rng_furn.poisson(area * density), 1 if area > 6 else 0, 14))
    for _ in range(n_items):
        kind = names[int(rng_furn.choice(len(names), p=p / p.sum()))]
        if r["kind"] == "corridor" and kind in ("table", "pillar", "desk"):
            kind = "cabinet"
        if kind == "pillar" and area < 30:
            kind = "crate"
        along, wr, dr, hr = _ITEMS[kind]
        for _try in range(30):
            w, d = rng_furn.uniform(*wr), rng_furn.uniform(*dr)
            h = height if kind == "pillar" else rng_furn.uniform(*hr)
            if along:
                side = int(rng_furn.integers(4))
                lo_s, hi_s = (iy0, iy1) if side < 2 else (ix0, ix1)
                if hi_s - lo_s < w + 0.1:
                    continue
                s0 = rng_furn.uniform(lo_s + 0.02, hi_s - 0.02 - w)
                fp = _side_rect(interior, side, s0, s0 + w, d)
                gap = 0.1
            else:
                side, s0 = -1, 0.0
                if kind == "table" and rng_furn.random() < 0.5:
                    w, d = d, w
                m = 0.7
                if ix1 - ix0 < w + 2 * m or iy1 - iy0 < d + 2 * m:
                    continue
                cx = rng_furn.uniform(ix0 + m + w / 2, ix1 - m - w / 2)
                cy = rng_furn.uniform(iy0 + m + d / 2, iy1 - m - d / 2)
                fp = (cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2)
                gap = 0.7
            if any(_rect_gap(fp, q[0]) < max(gap, q[1]) for q in placed):
                continue
            if any(_rect_gap(fp, f) < 0 and h > hmax for f, hmax in forbidden):
                continue
            placed.append((fp, gap, along, side, s0, s0 + w, h))
            mat = M.pick(f"furniture:{kind}", partial(_new_furniture, M, rng_mat))
            front = None
            if kind == "shelf":
                front = M.pick("furniture:bookshelf", lambda: M.add(
                    "bookshelf", rng_furn.uniform(280, 360), np.full(3, rng_furn.uniform(0.85, 1.0)), True))
            idx = [bld.add(lo, hi, mats, kind, item=len(items))
                   for lo, hi, mats in _item_boxes(kind, fp, h, mat, front, _FRONT_FACE.get(side, 0), height)]
            items.append({"kind": kind, "room": ri, "boxes": idx, "along": along, "side": side, "fp": fp})
            break
    return placed


def _place_posters(bld: _Builder, M: _Materials, rng_furn, knobs: dict, interior, sides: dict, placed: list,
                   height: float):
    """Posters (and whiteboards) on the walls of a room with this interior, clear of its openings (sides) and of
    the along-wall furniture placed in it."""
    ix0, iy0, ix1, iy1 = interior
    perim = 2 * ((ix1 - ix0) + (iy1 - iy0))
    n_posters = rng_furn.poisson(perim * knobs["poster_density"])
    taken = {s: [] for s in range(4)}
    for _ in range(n_posters):
        tpl = M.pick("poster", lambda: (
            POSTERS[int(rng_furn.integers(len(POSTERS)))] if rng_furn.random() > 0.12 else "whiteboard",
            rng_furn.uniform(0.5, 1.2), rng_furn.uniform(0.5, 1.0)))
        tex, pw, ph = tpl
        if tex == "whiteboard":
            pw, ph = 1.6, 1.0
        for _try in range(10):
            side = int(rng_furn.integers(4))
            lo_s, hi_s = (iy0, iy1) if side < 2 else (ix0, ix1)
            if hi_s - lo_s < pw + 0.4:
                continue
            s0 = rng_furn.uniform(lo_s + 0.2, hi_s - 0.2 - pw)
            z0 = rng_furn.uniform(1.0, 1.3) if tex == "whiteboard" else rng_furn.uniform(1.55, 1.75) - ph / 2
            z1 = z0 + ph
            if z1 > height - 0.15:
                continue
            blocked = any(s0 - 0.1 < b and a < s0 + pw + 0.1 for a, b, *_ in sides[side])
            blocked |= any(s0 - 0.1 < b and a < s0 + pw + 0.1 for a, b in taken[side])
            blocked |= any(q[2] and q[3] == side and q[4] < s0 + pw and s0 < q[5] and q[6] > z0 - 0.1
                           for q in placed)
            if blocked:
                continue
            taken[side].append((s0, s0 + pw))
            fp = _side_rect(interior, side, s0, s0 + pw, 0.015)
            lo, hi = np.array([fp[0], fp[1], z0]), np.array([fp[2], fp[3], z1])
            face = _FRONT_FACE[side]
            edge = M.add("plaster", 150.0, np.full(3, 0.95), False)
            mats = np.full(6, edge)
            if tex == "whiteboard":
                mats[face] = M.add("plaster", 200.0, np.full(3, 1.0), False)
            else:
                mats[face] = M.fit(tex, face, lo, hi, np.full(3, 1.0))
            bld.add(lo, hi, mats, "poster")
            break


def _furnish(bld: _Builder, M: _Materials, rng_mat, rng_furn, knobs: dict, style: dict, rooms, walls,
             height: float) -> list:
    """Furniture and posters, room by room, into bld; returns the furniture items
    [dict(kind, room, boxes, along, side, fp)] (``boxes``: their indices in bld)."""
    weights = {"shelf": 2, "cabinet": 2, "desk": 1.5, "table": 1.5, "crate": 1,
               "pillar": 0.7 if style["pillars"] else 0}
    names = list(weights)
    p = np.array([weights[k] for k in names], np.float64)
    items = []  # dict(kind, room, boxes idx, along, side, fp)
    for ri, r in enumerate(rooms):
        sides = _side_info(walls, ri, rooms)
        placed = _place_furniture(bld, M, rng_mat, rng_furn, knobs, rooms, ri, sides, names, p, items, height)
        _place_posters(bld, M, rng_furn, knobs, r["interior"], sides, placed, height)
    return items


def _move_furniture(rng_move, knobs: dict, rooms, items: list, lo, hi, mat, active):
    """The query-time world's box arrays (lo, hi, mat, active): some furniture moved, rotated or removed."""
    lo_m, hi_m, mat_m, act_m = lo.copy(), hi.copy(), mat.copy(), active.copy()
    rot_perm = np.array([3, 2, 0, 1, 4, 5])  # new face f takes the material of old face rot_perm[f]
    for it in items:
        if rng_move.random() >= knobs["furniture_moved_frac"]:
            continue
        ix0, iy0, ix1, iy1 = rooms[it["room"]]["interior"]
        idx = np.array(it["boxes"])
        if rng_move.random() < knobs["furniture_removed_frac"]:
            act_m[idx] = False
            continue
        fx0, fy0, fx1, fy1 = it["fp"]
        c = np.array([(fx0 + fx1) / 2, (fy0 + fy1) / 2])
        if not it["along"] and rng_move.random() < 0.3:  # rotate by 90 degrees about the centre
            for j in idx:
                l2, h2 = lo_m[j, :2] - c, hi_m[j, :2] - c
                lo_m[j, :2] = c + np.array([-h2[1], l2[0]])
                hi_m[j, :2] = c + np.array([-l2[1], h2[0]])
                mat_m[j] = mat_m[j][rot_perm]
        dist = rng_move.uniform(*knobs["move_distance"])
        if it["along"]:
            ax = 1 if it["side"] < 2 else 0
            delta = np.zeros(2)
            delta[ax] = dist * rng_move.choice([-1, 1])
        else:
            ang = rng_move.uniform(0, 2 * np.pi)
            delta = dist * np.array([np.cos(ang), np.sin(ang)])
        blo, bhi = lo_m[idx, :2].min(0), hi_m[idx, :2].max(0)
        delta = np.clip(delta, np.array([ix0, iy0]) - blo, np.array([ix1, iy1]) - bhi)
        lo_m[idx, :2] += delta
        hi_m[idx, :2] += delta
    return lo_m, hi_m, mat_m, act_m


def _added_furniture(M: _Materials, rng_move, knobs: dict, rooms) -> list:
    """Items that appear for the queries (``furniture_added`` per room): [(lo (3,), hi (3,), material)]."""
    added = []
    for ri, r in enumerate(rooms):
        if rng_move.random() >= knobs["furniture_added"]:
            continue
        ix0, iy0, ix1, iy1 = r["interior"]
        w, d, h = rng_move.uniform(0.4, 0.9), rng_move.uniform(0.4, 0.9), rng_move.uniform(0.4, 1.2)
        if ix1 - ix0 < w + 1 or iy1 - iy0 < d + 1:
            continue
        cx = rng_move.uniform(ix0 + 0.5 + w / 2, ix1 - 0.5 - w / 2)
        cy = rng_move.uniform(iy0 + 0.5 + d / 2, iy1 - 0.5 - d / 2)
        tex = FURNITURE_TEXTURES[int(rng_move.integers(len(FURNITURE_TEXTURES)))]
        m_new = M.add(tex, rng_move.uniform(*TEX_SCALE.get(tex, DEFAULT_TEX_SCALE)), _tint_for(rng_move, tex), True)
        added.append(((cx - w / 2, cy - d / 2, 0.0), (cx + w / 2, cy + d / 2, h), m_new))
    return added


def _ceiling_lights(rng_light, rooms, height: float):
    """Ceiling lights: each lights its own room only, with a per-room power.
    Returns lights [(x, y, z)], light_room [room index], light_power [float]."""
    lights, light_room, light_power = [], [], []
    for ri, r in enumerate(rooms):
        x0, y0, x1, y1 = r["interior"]
        nx, ny = max(1, int(round((x1 - x0) / 4.5))), max(1, int(round((y1 - y0) / 4.5)))
        power = rng_light.uniform(0.75, 1.15)
        for i in range(nx):
            for j in range(ny):
                lights.append((x0 + (i + 0.5) * (x1 - x0) / nx, y0 + (j + 0.5) * (y1 - y0) / ny, height - 0.05))
                light_room.append(ri)
                light_power.append(power)
    return lights, light_room, light_power


def _build_scene(knobs: dict, seed: int, name: str, style: dict, n_rooms: int) -> Scene:
    """The boxes, materials and lights of one floor (or ScanNet building) named ``name``, in the scans' world
    and in the queries' (furniture moved); no scans yet. Each purpose draws from its own seeded stream."""
    rng_layout = _rng(seed, name, "layout")
    rng_mat = _rng(seed, name, "materials")
    rng_furn = _rng(seed, name, "furniture")
    rng_move = _rng(seed, name, "moved")
    height = float(style["height"])
    rooms, walls = _layout(rng_layout, style, n_rooms)
    _add_openings(rng_layout, walls, rooms, style, knobs, height)

    repeat_floor = "scannet" if name.startswith("scannet-") else name  # training scenes share one entry
    M = _Materials(rng_mat, per_floor(knobs["texture_repeat_prob"], repeat_floor))
    outer_mat, room_mats, floor_mats, ceil_mats = _room_materials(M, rng_mat, knobs, rooms)

    bld = _Builder()
    for ri, r in enumerate(rooms):
        x0, y0, x1, y1 = r["rect"]
        bld.add((x0, y0, -SLAB_T), (x1, y1, 0.0), floor_mats[ri], "floor")
        bld.add((x0, y0, height), (x1, y1, height + SLAB_T), ceil_mats[ri], "ceiling")
    _wall_boxes(bld, walls, rooms, room_mats, outer_mat, height)
    items = _furnish(bld, M, rng_mat, rng_furn, knobs, style, rooms, walls, height)

    lo, hi = np.array(bld.lo), np.array(bld.hi)
    mat = np.array(bld.mat)
    item = np.array(bld.item, np.int64)
    active = np.ones(len(lo), bool)

    # Query-time world: some furniture moved / rotated / removed, some added.
    lo_m, hi_m, mat_m, act_m = _move_furniture(rng_move, knobs, rooms, items, lo, hi, mat, active)
    added = _added_furniture(M, rng_move, knobs, rooms)
    if added:
        a_lo = np.array([a[0] for a in added])
        a_hi = np.array([a[1] for a in added])
        a_mat = np.repeat(np.array([a[2] for a in added])[:, None], 6, 1)
        lo, hi = np.concatenate([lo, a_lo]), np.concatenate([hi, a_hi])
        mat = np.concatenate([mat, a_mat])
        active = np.concatenate([active, np.zeros(len(added), bool)])
        lo_m, hi_m = np.concatenate([lo_m, a_lo]), np.concatenate([hi_m, a_hi])
        mat_m = np.concatenate([mat_m, a_mat])
        act_m = np.concatenate([act_m, np.ones(len(added), bool)])
        item = np.concatenate([item, np.arange(len(items), len(items) + len(added))])
        bld.kind += ["added"] * len(added)

    lights, light_room, light_power = _ceiling_lights(_rng(seed, name, "lights"), rooms, height)

    return Scene(name=name, preset=knobs, seed=seed, style=style, height=height, rooms=rooms, walls=walls,
                 lo=lo, hi=hi, mat=mat, active=active,
                 lo_moved=lo_m, hi_moved=hi_m, mat_moved=mat_m, active_moved=act_m,
                 item=item, kind=bld.kind, materials=M.arrays(), lights=np.array(lights),
                 light_room=np.array(light_room, np.int64), light_power=np.array(light_power))


def _free_candidates(scene: Scene, rng, step: float, clearance: float, z: float, moved=False) -> np.ndarray:
    pts = []
    for r in scene.rooms:
        x0, y0, x1, y1 = r["interior"]
        xs = np.arange(x0 + clearance, x1 - clearance + 1e-9, step)
        ys = np.arange(y0 + clearance, y1 - clearance + 1e-9, step)
        if len(xs) and len(ys):
            gx, gy = np.meshgrid(xs, ys)
            pts.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1))
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    pts = pts + rng.uniform(-0.25 * step, 0.25 * step, pts.shape) * np.array([1, 1, 0])
    return pts[scene.distance_to_boxes(pts, moved) >= clearance]


def _place_scans(scene: Scene, knobs: dict):
    rng = _rng(scene.seed, scene.name, "scans")
    n = per_floor(knobs["scans_per_floor"], scene.name)
    cand = _free_candidates(scene, rng, 0.4, 0.5, 1.6)
    if len(cand) < n:
        raise RuntimeError(f"{scene.name}: not enough free space for {n} scans")
    cand = cand[rng.permutation(len(cand))]
    spacing = knobs["scan_spacing"]
    chosen = []
    while len(chosen) < n:
        for p in cand:
            if len(chosen) >= n:
                break
            if all(np.linalg.norm(p[:2] - q[:2]) >= spacing for q in chosen):
                chosen.append(p)
        spacing *= 0.8
    ids = np.sort(rng.choice(np.arange(1, 201), size=n, replace=False))
    scans = []
    for sid, p in zip(ids, chosen):
        theta = rng.uniform(0, 2 * np.pi)
        R = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
        c = np.array([p[0], p[1], rng.uniform(*knobs["scan_height"])])
        scans.append((f"{sid:03d}", pose_matrix(R, c)))
    scene.scans = scans


def build_floor(preset, seed: int, floor: str) -> Scene:
    """Geometry, materials and scans of floor ``DUC1`` or ``DUC2`` (deterministic).

    preset: a preset name or a dict of knobs (see ``resolve_preset``).
    """
    if floor not in FLOOR_STYLES:
        raise ValueError(f"Unknown floor {floor!r}, expected one of {FLOORS}")
    knobs = _knobs(preset)
    scene = _build_scene(knobs, seed, floor, FLOOR_STYLES[floor], per_floor(knobs["rooms_per_floor"], floor))
    _place_scans(scene, knobs)
    return scene
