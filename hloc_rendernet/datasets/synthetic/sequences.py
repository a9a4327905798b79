"""Training sequences at scale (the ``sequences`` preset): ScanNet-layout walks, each through a building of its own
that no InLoc-layout preset has, one scene per worker process, resumable scene by scene.

Scene k (``sceneXXXX_00``) depends only on the seed and the knobs other than ``scannet_scenes``: its building is
drawn from the preset's ranges by the stream (seed, "sequences", name, "style") (rooms along the corridor, room and
corridor sizes, storey height, doors, pillars, and the building knobs ``furniture_density`` ...
``texture_repeat_prob``, see ``BUILDING_KNOBS``), its boxes and materials by (seed, "sequences-" + name, purpose),
its walk and its frames' look by (seed, "sequences", name, ...). So the scenes can be made in any order, by any
number of processes, and a run asked for more (or fewer) scenes keeps the ones already written.

Why the buildings are not any benchmark's: every building of an InLoc-layout preset (``tiny``, ``demo``,
``benchmark``, ``inloc``), of any seed, is a floor ``DUC1`` / ``DUC2`` or one of its training scenes, all made with
one of the two ``FLOOR_STYLES``, whose storey heights are 3.0 m and 2.7 m; a sequence building's storey height is
drawn from a 5 cm grid that leaves those two out (:func:`storey_heights`), so its walls and ceilings are never a
benchmark building's, whatever the seed and whatever the random streams give. Beyond that guarantee, their random
streams are their own (the tags "sequences" / "sequences-sceneXXXX_00" are words of the stream's seed that no
benchmark building uses), and their sizes and densities are drawn per scene from ranges wider than the two floor
styles'. The texture pool is the one fixed pool of the generator; the materials made from it (which texture, its
scale, tint and offset, how often one repeats) are drawn per scene.

Nothing moves in these buildings (the sequences see only the scans' world), and the frames are rendered and written
exactly as the InLoc-layout presets' training scenes are (``writers._write_scannet_scene``).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import re
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ... import logger
from .layout import FLOOR_STYLES, _build_scene
from .presets import _rng
from .scene import Scene
from .writers import SCANNET_INTRINSICS, _write_scannet_scene, scene_name

STREAM = "sequences"
SCENE_NAME = re.compile(r"scene(\d{4})_00")
# Drawn per scene from the preset's value (a number or a (min, max) range), then passed to the building as a knob.
BUILDING_KNOBS = ("furniture_density", "poster_density", "window_prob", "bare_wall_prob", "accent_wall_prob",
                  "texture_repeat_prob")
# The storey heights of the floor styles, which every InLoc-layout preset's buildings have: no sequence building has.
BENCHMARK_HEIGHTS = tuple(sorted({float(s["height"]) for s in FLOOR_STYLES.values()}))
# Nothing moves: the query-time world of a sequence building is its scans' world (the sequences see only this one).
_STATIC = {"furniture_moved_frac": 0.0, "furniture_removed_frac": 0.0, "furniture_added": 0.0,
           "move_distance": (0.0, 0.0)}


def _range(value, what: str) -> tuple[float, float]:
    lo, hi = (float(v) for v in np.broadcast_to(np.asarray(value, np.float64), (2,)))
    if not lo <= hi:
        raise ValueError(f"The sequences knob {what} = {value!r} is not a number or a (min, max) range.")
    return lo, hi


def _draw(rng, value, what: str) -> float:
    """A knob's value for one scene: the number itself, or uniform in its (min, max) range (one draw either way)."""
    return float(rng.uniform(*_range(value, what)))


def storey_heights(value) -> np.ndarray:
    """The storey heights (m) a sequence building may have: the 5 cm steps in ``value`` (a number or a (min, max)
    range) without the floor styles' ``BENCHMARK_HEIGHTS``."""
    lo, hi = _range(value, "storey_height")
    grid = np.arange(int(np.ceil(lo * 20 - 1e-6)), int(np.floor(hi * 20 + 1e-6)) + 1) / 20.0
    grid = grid[np.abs(grid[:, None] - np.array(BENCHMARK_HEIGHTS)[None]).min(1) > 1e-6]
    if not grid.size:
        raise ValueError(f"storey_height {value!r} leaves no height on the 5 cm grid other than the benchmark "
                         f"floors' {BENCHMARK_HEIGHTS} m.")
    return grid


def check_knobs(knobs: dict):
    """Raise ValueError unless every per-scene knob is a number or a (min, max) range that leaves a storey height."""
    for key in ("scannet_rooms", "room_size", "corridor_width", "room_door_prob") + BUILDING_KNOBS:
        _range(knobs[key], key)
    storey_heights(knobs["storey_height"])
    if int(knobs["scannet_scenes"]) < 0 or int(knobs["scannet_frames"]) < 1:
        raise ValueError(f"scannet_scenes {knobs['scannet_scenes']} and scannet_frames {knobs['scannet_frames']}: "
                         "expected at least 0 scenes of at least 1 frame.")


def sequence_building(knobs: dict, seed: int, k: int) -> tuple[Scene, dict]:
    """The building of scene k (deterministic): (scene, the scene's own knobs, with its drawn style under
    ``"style"`` and its number of rooms under ``"rooms"``)."""
    name = scene_name(k)
    rng = _rng(seed, STREAM, name, "style")
    rooms_lo, rooms_hi = (int(round(v)) for v in _range(knobs["scannet_rooms"], "scannet_rooms"))
    n_rooms = int(rng.integers(rooms_lo, rooms_hi + 1))
    height = float(rng.choice(storey_heights(knobs["storey_height"])))
    room_w = _draw(rng, knobs["room_size"], "room_size")
    room_d = _draw(rng, knobs["room_size"], "room_size")
    corridor = _draw(rng, knobs["corridor_width"], "corridor_width")
    style = {"corridor_width": (0.9 * corridor, 1.1 * corridor),
             "room_width": (0.75 * room_w, 1.25 * room_w),
             "room_depth": (0.85 * room_d, 1.15 * room_d),
             "corridor_ext": (0.0, float(rng.uniform(0.5, 4.0))),
             "height": height,
             "door_width": (1.0, float(rng.uniform(1.2, 2.0))),
             "door_height": float(min(height - 0.35, rng.uniform(2.05, 2.4))),
             "room_door_prob": _draw(rng, knobs["room_door_prob"], "room_door_prob"),
             "pillars": bool(rng.random() < knobs["pillar_prob"]),
             "offset": (0.0, 0.0, 0.0)}
    scene_knobs = {**knobs, **_STATIC, **{key: _draw(rng, knobs[key], key) for key in BUILDING_KNOBS}}
    scene = _build_scene(scene_knobs, seed, f"{STREAM}-{name}", style, n_rooms)
    return scene, {**scene_knobs, "style": style, "rooms": n_rooms}


def scene_complete(folder: Path, knobs: dict) -> bool:
    """Whether a scene folder holds its intrinsics and every frame's pose file (each frame's last file)."""
    folder = Path(folder)
    return all((folder / "intrinsic" / f).is_file() for f in SCANNET_INTRINSICS) and \
        all((folder / "pose" / f"{i}.txt").is_file() for i in range(int(knobs["scannet_frames"])))


def generate_scene(root: Path, knobs: dict, seed: int, k: int, progress: bool = True) -> tuple[str, float]:
    """Scene k into ``root/scannet/sceneXXXX_00`` (its finished frames kept); returns (name, seconds)."""
    start = time.perf_counter()
    name = scene_name(k)
    scene, own = sequence_building(knobs, seed, k)
    _write_scannet_scene(scene, own, seed, STREAM, name, Path(root) / "scannet" / name, workers=1, progress=progress)
    seconds = time.perf_counter() - start
    logger.info(f"{name}: {own['rooms']} rooms, storey {own['style']['height']:.2f} m, {int(scene.active.sum())} "
                f"boxes, {knobs['scannet_frames']} frames in {seconds:.0f} s.")
    return name, seconds


def generate_sequences(root: Path, knobs: dict, seed: int, workers: int) -> list[str]:
    """The ``scannet_scenes`` scenes into ``root/scannet``, the incomplete ones made again (``workers`` processes,
    one scene each; the bytes do not depend on it); returns the scene names."""
    root = Path(root)
    n = int(knobs["scannet_scenes"])
    todo = [k for k in range(n) if not scene_complete(root / "scannet" / scene_name(k), knobs)]
    workers = max(1, min(int(workers), len(todo)))
    logger.info(f"Sequences: {n - len(todo)} of {n} scenes already complete, {len(todo)} to generate "
                f"({workers} worker process{'es' if workers > 1 else ''}).")
    if workers == 1:
        for k in todo:
            generate_scene(root, knobs, seed, k)
        return [scene_name(k) for k in range(n)]
    # spawn: a fresh interpreter per worker, safe whatever threads the caller runs (a trainer's torch / OpenMP)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as ex:
        futures = [ex.submit(generate_scene, root, knobs, seed, k, False) for k in todo]
        try:
            for f in tqdm(concurrent.futures.as_completed(futures), total=len(futures), desc="sequences"):
                f.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise
    return [scene_name(k) for k in range(n)]
