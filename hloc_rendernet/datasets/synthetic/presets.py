"""Presets and conventions of the generator: the difficulty knobs of each preset (documented in the package
docstring), the floors' names, the cutout grid, the geometric constants and the seeded random streams."""

from __future__ import annotations

import zlib

import numpy as np

GENERATOR_VERSION = "3"

_COMMON = {
    "furniture_density": 0.10,
    "poster_density": 0.10,
    "window_prob": 0.5,
    "bare_wall_prob": 0.4,
    "accent_wall_prob": 0.3,
    "texture_repeat_prob": 0.35,
    "furniture_moved_frac": 0.3,
    "furniture_removed_frac": 0.25,
    "furniture_added": 0.3,
    "move_distance": (0.3, 1.0),
    "scan_height": (1.5, 1.7),
    "query_height": (1.2, 1.8),
    "query_pitch": 15.0,
    "query_roll": 5.0,
    "query_clearance": 0.3,
    "query_max_scan_dist": 3.5,
    "query_min_median_depth": 1.2,
    "query_min_textured": 0.4,
    "query_min_visible": 0.3,
    "exposure": (0.6, 1.6),
    "white_balance": 0.08,
    "gamma": (0.85, 1.15),
    "noise_sigma": 2.5,
    "blur_sigma": 0.6,
    "vignetting": 0.25,
    "overlap_grid": 8,
    "overlap_min": 0.05,
    "overlap_depth_tol": 0.05,
    "scannet_step": 0.3,
    "jpeg_quality": 92,
}
# What real scans have (off but in the inloc preset; see the package docstring). Added after generator version 3:
# a dataset's marker records them only when they are on, so the datasets of the earlier presets, whose bytes
# they do not change, keep their markers.
SCAN_KNOBS_OFF = {
    "registration_error": (0.0, 0.0),
    "depth_noise": (0.0, 0.0),
    "scan_max_range": 0.0,
    "missing_dark": (0.0, 0.0),
    "missing_random": 0.0,
    "scan_exposure": (1.0, 1.0),
    "scan_white_balance": 0.0,
}
_COMMON.update(SCAN_KNOBS_OFF)

PRESETS = {
    # For tests: a few seconds.
    "tiny": {**_COMMON,
             "rooms_per_floor": 1,
             "window_prob": 1.0,
             "scans_per_floor": 2,
             "scan_spacing": 2.5,
             "cutout_size": (160, 120),
             "queries_per_floor": 2,
             "query_render_size": (252, 189),
             "query_min_scan_dist": 1.0,
             "query_min_visible": 0.1,
             "scannet_scenes": 1,
             "scannet_frames": 10,
             "scannet_rooms": 1,
             "scannet_color_size": (160, 120),
             "scannet_depth_size": (80, 60)},
    # For the README demo: under a minute on 2 cores.
    "demo": {**_COMMON,
             "rooms_per_floor": 4,
             "scans_per_floor": 4,
             "scan_spacing": 4.0,
             "cutout_size": (320, 240),
             "queries_per_floor": 10,
             "query_render_size": (504, 378),
             "query_min_scan_dist": 1.0,
             "query_max_scan_dist": 3.0,
             "scannet_scenes": 2,
             "scannet_frames": 30,
             "scannet_rooms": 3,
             "scannet_color_size": (640, 480),
             "scannet_depth_size": (320, 240)},
    # InLoc-like hardness: a few minutes.
    "benchmark": {**_COMMON,
                  "rooms_per_floor": 7,
                  "scans_per_floor": 8,
                  "scan_spacing": 4.5,
                  "cutout_size": (512, 384),
                  "queries_per_floor": 30,
                  "query_render_size": (1008, 756),
                  "query_min_scan_dist": 2.0,
                  "scannet_scenes": 4,
                  "scannet_frames": 60,
                  "scannet_rooms": 5,
                  "scannet_color_size": (640, 480),
                  "scannet_depth_size": (320, 240)},
}
# InLoc's proportions, over the benchmark preset (see "The inloc preset" in the package docstring for the facts
# behind each value).
PRESETS["inloc"] = {**PRESETS["benchmark"],
                    "rooms_per_floor": {"DUC1": 20, "DUC2": 50},
                    "scans_per_floor": {"DUC1": 42, "DUC2": 30},
                    "scan_spacing": 3.0,
                    "texture_repeat_prob": {"DUC1": 0.9, "DUC2": 0.45, "scannet": 0.6},
                    "queries_per_floor": 60,
                    "query_max_scan_dist": 4.0,
                    "registration_error": (0.03, 0.3),
                    "depth_noise": (0.005, 0.002),
                    "scan_max_range": 15.0,
                    "missing_dark": (35.0, 0.8),
                    "missing_random": 0.005,
                    "scan_exposure": (0.7, 1.4),
                    "scan_white_balance": 0.04}

# Only training sequences, at scale: no InLoc database or queries (``sequences_only``); each scene's building is
# drawn from these ranges (a number, or a (min, max) range drawn per scene). See "The sequences preset" in the
# package docstring and the sequences module.
PRESETS["sequences"] = {"sequences_only": True,
                        "scannet_scenes": 40,
                        "scannet_frames": 100,
                        "scannet_rooms": (3, 10),
                        "scannet_color_size": (640, 480),
                        "scannet_depth_size": (320, 240),
                        "scannet_step": 0.3,
                        "room_size": (2.6, 8.5),
                        "corridor_width": (1.6, 3.4),
                        "storey_height": (2.5, 3.5),
                        "room_door_prob": (0.2, 0.6),
                        "pillar_prob": 0.4,
                        "furniture_density": (0.04, 0.2),
                        "poster_density": (0.02, 0.25),
                        "window_prob": (0.0, 1.0),
                        "bare_wall_prob": (0.1, 0.7),
                        "accent_wall_prob": (0.0, 0.6),
                        "texture_repeat_prob": (0.0, 0.7),
                        "jpeg_quality": 92}
# The presets that write an InLoc-layout dataset (floors, cutouts, queries; pipelines and benches run on them).
INLOC_PRESETS = tuple(n for n, k in PRESETS.items() if not k.get("sequences_only"))

FLOORS = ("DUC1", "DUC2")
BUILDING = "DUC"  # building name in InLoc's file names, for both floors

CUTOUT_YAWS = tuple(range(0, 360, 30))
CUTOUT_PITCHES = (-30, 0, 30)
CUTOUT_HFOV = 60.0
QUERY_SIZE = (4032, 3024)
QUERY_DIR = "query/iphone7"

WALL_T = 0.15          # wall thickness (m)
SLAB_T = 0.2           # floor / ceiling slab thickness (m)
XYZ_QUANT = 2.0 ** -14  # XYZcut quantization (m); exact in binary, compresses well

# Face f of a box: normal axis f // 2, sign -1 for even f, +1 for odd. Texture coordinates on
# the face: u = U_SIGN * p[U_AXIS] (image-right when looking at the face), v = V_SIGN * p[V_AXIS].
FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], np.float64)
FACE_U_AXIS = np.array([1, 1, 0, 0, 0, 0])
FACE_U_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, 1.0, 1.0])
FACE_V_AXIS = np.array([2, 2, 2, 2, 1, 1])
FACE_V_SIGN = np.array([-1.0, -1.0, -1.0, -1.0, 1.0, -1.0])


def _tag(x) -> int:
    return zlib.crc32(str(x).encode()) if not isinstance(x, (int, np.integer)) else int(x) & 0xFFFFFFFF


def _rng(seed: int, *tags) -> np.random.Generator:
    """A generator seeded by (seed, purpose tags): independent streams, stable across runs."""
    return np.random.default_rng(np.random.SeedSequence([_tag(seed)] + [_tag(t) for t in tags]))


def resolve_preset(preset) -> tuple[str, dict]:
    """(name, knobs) from a preset name or a dict of knobs (``base`` names the preset it overrides)."""
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"Unknown preset {preset!r}, expected one of {sorted(PRESETS)}.")
        return preset, dict(PRESETS[preset])
    preset = dict(preset)
    base = preset.pop("base", "demo")
    name = preset.pop("name", f"custom-{base}")
    unknown = set(preset) - set(PRESETS[base])
    if unknown:
        raise ValueError(f"Unknown synthetic preset knobs: {sorted(unknown)}")
    return name, {**PRESETS[base], **preset}


def per_floor(value, floor: str):
    """A knob's value on ``floor``: the knob itself, or its entry when it is a dict by floor."""
    if isinstance(value, dict):
        if floor not in value:
            raise ValueError(f"The knob {value!r} has no entry for floor {floor!r}.")
        return value[floor]
    return value


def _knobs(preset) -> dict:
    """Knobs of an InLoc-layout dataset from a preset name, an override dict, or a complete knobs dict."""
    if isinstance(preset, dict) and set(PRESETS["tiny"]) <= set(preset):
        return preset
    name, knobs = resolve_preset(preset)
    if knobs.get("sequences_only"):
        raise ValueError(f"Preset {name!r} writes only ScanNet-layout training sequences: it has no floors, "
                         f"cutouts or queries (InLoc-layout presets: {list(INLOC_PRESETS)}).")
    return knobs
