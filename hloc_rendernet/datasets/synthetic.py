"""Procedural indoor buildings written in the real InLoc dataset's layout.

The generator builds two floors, ``DUC1`` (large rooms) and ``DUC2`` (narrow corridors and
small rooms), out of axis-aligned boxes (thin walls with door and window gaps, floor and
ceiling slabs, furniture, posters), ray-casts them exactly (slab method, vectorized in numpy)
and writes::

    DIR/database/cutouts/DUC1/024/DUC_cutout_024_150_-30.jpg      (+ .jpg.mat: XYZcut, RGBcut)
    DIR/database/alignments/DUC1/transformations/DUC_trans_024.txt (P_after_GICP on lines 8..11)
    DIR/query/iphone7/DUC1_IMG_0001.JPG                          (4032 x 3024, phone-like)
    DIR/query_poses.txt                 name qw qx qy qz tx ty tz (cam_from_world, ground truth)
    DIR/queries_with_intrinsics.txt     query/iphone7/DUC1_IMG_0001.JPG SIMPLE_PINHOLE 4032 3024 3136 2016 1512
    DIR/query_overlaps.txt              query_name db_name overlap   (overlap >= overlap_min)
    DIR/scannet/scene0000_00/{color/i.jpg, depth/i.png, pose/i.txt, intrinsic/*.txt}
    DIR/synthetic.json                  marker (preset, seed, version), written last

so that the code that reads the real InLoc (and ScanNet) runs unchanged on it.

Conventions
-----------
- World: z up, metres. DUC2 is shifted by +100 m in x so the floors never collide.
- Cutouts: ``CUTOUT_YAWS`` x ``CUTOUT_PITCHES`` per scan, horizontal FOV 60 degrees, centred
  principal point; the ray of pixel (u, v) (hloc convention: centre of the top-left pixel is
  (0, 0)) is ``K^-1 [u + 0.5, v + 0.5, 1]``. ``XYZcut[v, u]`` is the 3D point hit by that ray,
  in the scan's frame (float64, quantized to 2^-14 m so the .mat compresses; NaN where the ray
  leaves the building through a window). ``world = P_after_GICP @ [XYZcut, 1]``.
  cam_from_world of a cutout = ``look_at_rotation(yaw, pitch) @ R_scan^T`` (see ``cutout_pose``).
- Queries: camera ``query_camera()`` (hloc's iPhone 7 rule, f = 4032 * 28 / 36); rendered at
  ``query_render_size`` and upsampled with pixel-corner aligned bilinear interpolation, which
  keeps the geometry exact. Poses are in ``query_poses.txt`` (basename as name, like hloc's
  results files).
- query_overlaps.txt (not part of InLoc): fraction of the query's pixels (on a grid of
  ``overlap_grid`` x coarser than the internal render) whose ground-truth 3D point is seen by
  the cutout (projects inside it and the cutout's own depth agrees within ``overlap_depth_tol``).
  Furniture that moved is not seen by any cutout. It is the ground truth for retrieval recall.
- ScanNet export: ``pose/i.txt`` is camera-to-world (OpenCV axes), ``depth/i.png`` 16-bit z-depth
  in millimetres (0 = no hit); the 4 x 4 intrinsics use the same principal point convention as
  everything here (cx = width / 2, pixel (u, v) looks along K^-1 [u + 0.5, v + 0.5, 1]).
- Deterministic: every random choice comes from ``np.random.default_rng`` seeded by
  (seed, purpose); the same (preset, seed) gives the same bytes (the MAT header's date is
  replaced by a fixed text).

Python API
----------
``main(output, preset="demo", seed=0, overwrite=False, workers=None) -> Path``
    write (or find) the dataset; ``preset`` is a name or a dict of knobs with ``base``.
``build_floor(preset, seed, floor) -> Scene``
    the floor's geometry; ``scene.raycast(origins, dirs, moved=False)`` ->
    dict(depth, points, colors, box_id, face, material); ``scene.scans`` = [(scan_id,
    world_from_scan)]; ``scene.query_poses()`` = [cam_from_world]; ``moved=True`` is the
    query-time world (furniture moved).
``render_view(scene, camera, cam_from_world, moved=False) -> (rgb, xyz_world)``
``cutout_camera(preset)``, ``cutout_pose(world_from_scan, yaw, pitch)``, ``cutout_name(...)``,
``query_camera()``, ``render_query(scene, i)``, ``camera_rays(camera, cam_from_world)``.

Difficulty knobs (keys of each ``PRESETS`` entry; pass a dict to ``main`` to override them)
----------------------------------------------------------------------------------------
Building
    rooms_per_floor         rooms along the corridor of each floor (+ the corridor itself); this knob and
                            scans_per_floor take one number for both floors or a dict by floor.
    furniture_density       furniture items per m^2 of room floor.
    poster_density          posters per metre of wall (distinctive, but possibly repeated).
    window_prob             probability that an outer wall segment gets a window (NaN in XYZcut).
    bare_wall_prob          probability that a new wall material is bare plaster (near-uniform
                            colour, very weak noise) instead of a textured wallpaper / photo.
    accent_wall_prob        probability that one wall of a room gets a material of its own.
    texture_repeat_prob     probability that a new wall / floor / furniture material or poster
                            reuses one already used on the floor (same photo, same scale):
                            the main source of retrieval ambiguity, as in InLoc. One number, or a
                            dict by floor with a ``scannet`` entry for the training sequences.
Changes between the scans and the queries
    furniture_moved_frac    fraction of furniture items moved in the query-time world.
    furniture_removed_frac  share of the moved items that are removed instead of moved.
    furniture_added         per room, probability that a new item appears for the queries.
    move_distance           (min, max) translation of a moved item, metres.
Database
    scans_per_floor         number of scans per floor.
    scan_spacing            minimum distance between two scans (relaxed if the floor is too
                            small to place scans_per_floor of them).
    scan_height             (min, max) scanner height.
    cutout_size             (width, height) of the cutouts (4:3).
Queries
    queries_per_floor       number of queries per floor.
    query_render_size       internal ray-casting resolution (4:3, divides 4032 x 3024).
    query_min_scan_dist     minimum horizontal distance from a query to every scan.
    query_max_scan_dist     maximum horizontal distance from a query to its nearest scan (beyond
                            it, the scale change to every cutout defeats single-scale features).
    query_height, query_pitch, query_roll   pose ranges (height in m; +-degrees).
    query_clearance         minimum distance from the camera to any box.
    query_min_median_depth, query_min_textured, query_min_visible
                            a query is kept only if its median depth, the fraction of its
                            pixels on textured materials and the best fraction of its pixels
                            seen by one scan reach these values ("localizable in principle");
                            on a floor too small for them, they and query_min_scan_dist are
                            relaxed by 15% every 300 rejected tries (with a warning).
    exposure                (min, max) per-query gain, log-uniform.
    white_balance           std of the per-channel log gains.
    gamma                   (min, max) gamma change.
    noise_sigma             Gaussian sensor noise (8-bit levels, at the internal resolution).
    blur_sigma              extra Gaussian blur (pixels of the internal resolution).
    vignetting              relative darkening at the image corners.
What real scans have (all off except in the ``inloc`` preset; the exact geometry of the other presets is why a
rendered view is nearly a real one there)
    registration_error      (translation std m, rotation std degrees), per axis: P_after_GICP in the alignment
                            file is the true world_from_scan composed with this rigid error in the scan's frame,
                            so the world 3D of every cutout pixel is off by it; the queries' ground truth is exact.
    depth_noise             (absolute m, relative) std of the range noise along each XYZcut ray.
    scan_max_range          no return (NaN in XYZcut) beyond this range, m (0: unlimited).
    missing_dark            (luma threshold 0..255 of the exact render, probability): no return on dark surfaces.
    missing_random          probability of a missing return anywhere (speckle dropouts).
    scan_exposure           (min, max) gain of a scan's RGB, log-uniform, one draw per scan.
    scan_white_balance      std of a scan's per-channel log gains.
Overlaps
    overlap_grid, overlap_min, overlap_depth_tol
ScanNet sequences
    scannet_scenes, scannet_frames, scannet_rooms, scannet_color_size, scannet_depth_size,
    scannet_step (metres between frames)
Output
    jpeg_quality

The inloc preset
----------------
Built from InLoc's published facts (Taira et al., CVPR 2018; the RenderNet paper's setup), before any VA row
was run on it; where a value departs from InLoc's, the reason is given.

- Scale. The paper's InLoc has 4,680 database cutouts (36 per scan: 12 yaws x pitch -30/0/30, as here) and 356
  queries, and hloc retrieves the top 40: 0.85% of the database. ``scans_per_floor`` 42 on DUC1 and 30 on DUC2
  give 72 scans and 2,592 cutouts (top-40 = 1.5% of them; the ``benchmark`` preset's 576 made it 6.9%),
  ``queries_per_floor`` 60 gives 120 queries. The scans are split so that both floors have one scan per
  25 m^2 or so of room floor (DUC1 1,059 m^2 on seed 0, DUC2 742 m^2 with its 50 small rooms): with 36 scans on
  DUC2's 20 rooms (324 m^2), only 5% of its free floor was 2 m from every scan, so its queries could not be
  placed as InLoc's are. Cutouts are 512 x 384 (InLoc's are 1600 x 1200): generation, extraction and disk scale
  with the pixels, and the queries are resized to 640 px for XFeat anyway.
- Retrieval ambiguity as InLoc has it: DUC1 and DUC2 are university floors of many alike offices along
  corridors with the same furniture, posters and wall finishes in many rooms. ``rooms_per_floor`` 20 (DUC1's
  large rooms) and 50 (DUC2's small ones) along one corridor; ``texture_repeat_prob`` 0.9 on DUC1, 0.45 on
  DUC2 (0.6 for the training sequences, 0.35 in the other presets): most materials and posters recur in other
  rooms. Tuned with the Baseline and the oracle row only, on seed 0 (docs/inloc.md): at 0.6 on both floors,
  DUC1 had a real-only recall@40 of 83% (its large rooms were still told apart by their materials) and DUC2,
  whose 50 small rooms are alike by their size already, a Baseline of 10% at (1 m, 10 deg); at 0.9 / 0.45,
  recall@40 is 70% / 57%, the Baseline 33% / 18% at (1 m, 10 deg), and oracle retrieval 30 points above it.
- What real scans have. InLoc's cutouts come from a terrestrial laser scanner; each scan was registered to the
  building by GICP (``P_after_GICP``), which leaves an error of a few centimetres and tenths of a degree:
  ``registration_error`` (0.03 m, 0.3 degrees) per axis. Laser returns are noisy (``depth_noise`` 5 mm + 0.2%) and
  missing on glass (windows: already NaN), dark (``missing_dark``: luma < 35 dropped with probability 0.8) and
  distant surfaces (``scan_max_range`` 15 m), with speckle dropouts (``missing_random`` 0.5%). Scans were taken
  at different times and under different light: ``scan_exposure`` (0.7, 1.4), ``scan_white_balance`` 0.04.
- Queries. InLoc's are iPhone 7 photos (4032 x 3024) taken in between the scans, often several metres from any
  of them: ``query_min_scan_dist`` 2 m to every scan, ``query_max_scan_dist`` 4 m to the nearest one (beyond
  that the scale change defeats a single-scale detector).
- Evaluation: InLoc's leaderboard thresholds, (0.25 m, 10 deg) / (0.5 m, 10 deg) / (1 m, 10 deg).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import io as _io
import json
import os
import shutil
import time
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import scipy.io
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from .. import logger
from ..geometry import (camera_center, camera_matrix, invert_pose, look_at_rotation, make_camera,
                        pose_matrix, scale_camera)
from ..io import write_intrinsics, write_poses
from .inloc import IPHONE7_FOCAL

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
# What real scans have (off but in the inloc preset; see the module docstring). Added after generator version 3:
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
# InLoc's proportions, over the benchmark preset (see "The inloc preset" in the module docstring for the facts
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
_MAT_HEADER = b"MATLAB 5.0 MAT-file, Platform: posix, Created by: hloc_rendernet.datasets.synthetic"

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


# --------------------------------------------------------------------------------------
# Textures
# --------------------------------------------------------------------------------------

TEX_SIZE = 512
_PHOTOS = ("astronaut", "brick", "camera", "cat", "chelsea", "coffee", "coins", "grass", "gravel",
           "horse", "moon", "page", "rocket", "text", "hubble_deep_field", "immunohistochemistry",
           "colorwheel", "retina", "stereo_motorcycle", "clock", "cell", "checkerboard")
_GRAY_PHOTOS = {"brick", "camera", "coins", "grass", "gravel", "horse", "moon", "page", "text",
                "clock", "cell", "checkerboard"}
WALLPAPERS = ("brick", "stripes", "coins", "page", "text", "moon", "checkerboard",
              "hubble_deep_field", "cell", "immunohistochemistry", "concrete", "wood")
POSTERS = ("astronaut", "camera", "cat", "chelsea", "coffee", "rocket", "horse", "colorwheel", "retina",
           "stereo_motorcycle", "clock", "page", "text", "hubble_deep_field", "immunohistochemistry",
           "collage0", "collage1", "collage2", "collage3")
FURNITURE_TEXTURES = ("wood", "wood", "wood", "concrete", "gravel", "moon", "immunohistochemistry", "brick")


# Texels per metre of a texture used as a repeated pattern (wallpaper, furniture, floor).
TEX_SCALE = {"text": (600, 1000), "page": (600, 1000), "brick": (180, 320), "checkerboard": (250, 500),
             "coins": (400, 700), "stripes": (200, 400), "concrete": (150, 300), "wood": (300, 500),
             "gravel": (300, 500), "grass": (300, 500), "moon": (250, 450), "cell": (300, 600)}
DEFAULT_TEX_SCALE = (250, 500)


def _load_photo(name: str) -> np.ndarray:
    import skimage.data
    im = skimage.data.stereo_motorcycle()[0] if name == "stereo_motorcycle" else getattr(skimage.data, name)()
    im = np.asarray(im)
    if im.dtype == bool:
        im = cv2.GaussianBlur(im.astype(np.uint8) * 255, (0, 0), 1.0)
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, -1)
    im = np.ascontiguousarray(im[..., :3]).astype(np.uint8)
    h, w = im.shape[:2]
    s = min(h, w)
    im = im[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]
    return cv2.resize(im, (TEX_SIZE, TEX_SIZE), interpolation=cv2.INTER_AREA)


def _periodic_noise(rng, beta: float, size: int = TEX_SIZE) -> np.ndarray:
    """Seamless (periodic) noise with a 1/f^beta spectrum, zero mean, unit std."""
    f = np.fft.fftfreq(size)
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    fr[0, 0] = 1.0
    spec = np.fft.fft2(rng.standard_normal((size, size))) / fr ** beta
    spec[0, 0] = 0
    out = np.real(np.fft.ifft2(spec))
    return out / out.std()


def _to_u8(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    if x.ndim == 2:
        x = np.repeat(x[..., None], 3, -1)
    return np.round(x * 255).astype(np.uint8)


def _procedural_textures(photos: dict) -> dict:
    rng = _rng(2024, "texture-pool")
    S = TEX_SIZE
    y, x = np.mgrid[0:S, 0:S]
    tex = {}
    tex["plaster"] = _to_u8(0.88 + 0.010 * _periodic_noise(rng, 1.5) + 0.004 * _periodic_noise(rng, 0.3))
    tex["carpet"] = _to_u8(0.62 + 0.05 * _periodic_noise(rng, 0.2) + 0.03 * _periodic_noise(rng, 1.5))
    tex["concrete"] = _to_u8(0.62 + 0.07 * _periodic_noise(rng, 1.0) + 0.05 * _periodic_noise(rng, 0.3))
    tiles = np.full((S, S), 0.78)
    n = S // 4
    for i in range(4):
        for j in range(4):
            tiles[i * n:(i + 1) * n, j * n:(j + 1) * n] += 0.025 * rng.standard_normal()
    grout = ((x % n) < 3) | ((y % n) < 3)
    tiles[grout] = 0.55
    tex["floor_tiles"] = _to_u8(tiles + 0.012 * _periodic_noise(rng, 0.5))
    ceil = np.full((S, S), 0.95) + 0.008 * _periodic_noise(rng, 0.3)
    ceil[((x % n) < 2) | ((y % n) < 2)] = 0.8
    tex["ceiling_tiles"] = _to_u8(ceil)
    grain = 0.55 + 0.10 * np.sin(2 * np.pi * (y / S * 12 + 0.15 * _periodic_noise(rng, 2.0))) \
        + 0.05 * _periodic_noise(rng, 0.3)
    tex["wood"] = _to_u8(grain[..., None] * np.array([1.0, 0.74, 0.48]))
    stripes = np.zeros((S, 3))
    pos = 0
    while pos < S:
        w = int(rng.integers(8, 48))
        stripes[pos:pos + w] = 0.55 + 0.4 * rng.random(3)
        pos += w
    tex["stripes"] = _to_u8(stripes[None, :, :] * (1 + 0.01 * _periodic_noise(rng, 0.5))[..., None])
    shelf = np.full((S, S, 3), 0.12)
    for r in range(4):
        top, bottom = r * n, (r + 1) * n - 10
        shelf[bottom:(r + 1) * n] = 0.35
        pos = 0
        while pos < S:
            w = int(rng.integers(6, 22))
            hgt = int(rng.uniform(0.6, 0.95) * (bottom - top))
            col = 0.2 + 0.7 * rng.random(3)
            shelf[bottom - hgt:bottom, pos:pos + w - 1] = col
            if rng.random() < 0.3:
                lab = bottom - hgt + int(0.2 * hgt)
                shelf[lab:lab + 8, pos + 1:pos + w - 2] = 0.9
            pos += w
    tex["bookshelf"] = _to_u8(shelf)
    crop_names = [p for p in _PHOTOS if p not in ("checkerboard", "page", "text")]
    for k in range(4):
        img = np.ones((S, S, 3)) * (0.92 + 0.06 * rng.random(3))
        head = int(S * 0.14)
        img[:head] = 0.2 + 0.6 * rng.random(3)
        img[head // 3:head // 3 + 10, 20:20 + int(rng.integers(150, 400))] = 0.95
        rows, cols = (2, 2) if k % 2 == 0 else (3, 2)
        cell_h, cell_w = (S - head - 20) // rows, (S - 20) // cols
        for r in range(rows):
            for c in range(cols):
                ph = photos[crop_names[int(rng.integers(len(crop_names)))]]
                ch, cw = cell_h - 14, cell_w - 14
                sc = rng.uniform(0.3, 0.8)
                sh, sw = int(S * sc * ch / max(ch, cw)), int(S * sc * cw / max(ch, cw))
                y0, x0 = int(rng.integers(0, S - sh)), int(rng.integers(0, S - sw))
                crop = cv2.resize(ph[y0:y0 + sh, x0:x0 + sw], (cw, ch), interpolation=cv2.INTER_AREA)
                oy, ox = head + 10 + r * cell_h + 7, 10 + c * cell_w + 7
                img[oy:oy + ch, ox:ox + cw] = crop / 255.0
        tex[f"collage{k}"] = _to_u8(img)
    return tex


@dataclass
class TexturePool:
    """All textures, S x S RGB, with mip levels (S, S/2, ..., 4)."""

    names: list
    levels: list  # [(T, S_l, S_l, 3) uint8]

    def __post_init__(self):
        self.index = {n: i for i, n in enumerate(self.names)}
        # RGBA packed into uint32, flat: one 1D gather per tap.
        self.flat = [np.ascontiguousarray(np.concatenate([lv, np.zeros_like(lv[..., :1])], -1))
                     .view(np.uint32).reshape(-1) for lv in self.levels]

    def _bilinear(self, level: int, tid, s, t) -> np.ndarray:
        """Bilinear lookup at one mip level, texture repeated with mirroring."""
        n = TEX_SIZE >> level
        x = s / (1 << level) - 0.5
        y = t / (1 << level) - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0).astype(np.float32)[:, None]
        fy = (y - y0).astype(np.float32)[:, None]
        # Mirrored repeat (no seams between tiles); n is a power of 2.
        m = 2 * n - 1
        x0 = x0.astype(np.int64)
        y0 = y0.astype(np.int64)
        x1 = (x0 + 1) & m
        y1 = (y0 + 1) & m
        x0 &= m
        y0 &= m
        x0, x1, y0, y1 = (np.where(c >= n, m - c, c) for c in (x0, x1, y0, y1))
        base = tid.astype(np.int64) * (n * n)
        flat = self.flat[level]
        y0 = base + y0 * n
        y1 = base + y1 * n

        def tap(idx):
            return np.take(flat, idx).view(np.uint8).reshape(-1, 4)[:, :3]

        c = tap(y0 + x0) * ((1 - fx) * (1 - fy))
        c += tap(y0 + x1) * (fx * (1 - fy))
        c += tap(y1 + x0) * ((1 - fx) * fy)
        c += tap(y1 + x1) * (fx * fy)
        return c * np.float32(1 / 255)

    def sample(self, tid, s, t, level) -> np.ndarray:
        """Trilinear lookup: texture ids (N), texel coords (N) at level 0, mip level (N)."""
        out = np.empty((len(tid), 3), np.float32)
        level = np.clip(level, 0, len(self.levels) - 1)
        l0 = np.floor(level).astype(np.int64)
        frac = (level - l0).astype(np.float32)
        for lv in np.unique(l0):
            m = l0 == lv
            c = self._bilinear(int(lv), tid[m], s[m], t[m])
            if lv + 1 < len(self.levels):
                f = frac[m][:, None]
                c = c * (1 - f) + self._bilinear(int(lv) + 1, tid[m], s[m], t[m]) * f
            out[m] = c
        return out


def _bomb(s: np.ndarray, t: np.ndarray, mat: np.ndarray, bombed: np.ndarray):
    """Texture bombing: each TEX_SIZE x TEX_SIZE cell of a tiled material reads the texture at
    its own pseudo-random offset (hash of material and cell).

    A plainly tiled texture repeats with a period of one tile, so matches against the copy one
    period away agree on a pose shifted by that period (a 2-4 m error with a perfect rotation
    and hundreds of inliers). Real repeated textures in InLoc look alike but are not copies:
    bombing keeps the look of the material and breaks the exact translational repetition.
    s, t, mat, bombed: (N,) texel coordinates, material ids, whether the material is tiled.
    """
    cs, ct = np.floor(s / TEX_SIZE).astype(np.int64), np.floor(t / TEX_SIZE).astype(np.int64)
    h = (cs * 73856093) ^ (ct * 19349663) ^ (mat.astype(np.int64) * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    off_s = ((h >> 7) & 1023) * (TEX_SIZE / 1024.0)
    off_t = ((h >> 17) & 1023) * (TEX_SIZE / 1024.0)
    return np.where(bombed, s + off_s, s), np.where(bombed, t + off_t, t)


@lru_cache(maxsize=1)
def texture_pool() -> TexturePool:
    """The fixed texture pool (skimage photos + procedural patterns), identical for all seeds."""
    photos = {name: _load_photo(name) for name in _PHOTOS}
    tex = {**photos, **_procedural_textures(photos)}
    names = sorted(tex)
    level0 = np.stack([tex[n] for n in names], 0)
    levels = [level0]
    while levels[-1].shape[1] > 4:
        prev = levels[-1].astype(np.float32)
        nxt = 0.25 * (prev[:, 0::2, 0::2] + prev[:, 1::2, 0::2] + prev[:, 0::2, 1::2] + prev[:, 1::2, 1::2])
        levels.append(np.round(nxt).astype(np.uint8))
    return TexturePool(names, levels)


# --------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------

class _Materials:
    """Material table of one scene, with reuse across rooms (texture repetition)."""

    def __init__(self, rng, repeat_prob: float):
        self.rng = rng
        self.repeat_prob = repeat_prob
        self.tex, self.scale, self.offset, self.tint, self.textured, self.bombed = [], [], [], [], [], []
        self.used: dict[str, list] = {}

    def add(self, tex: str, scale, tint, textured: bool, offset=None, bombed: bool = True) -> int:
        pool = texture_pool()
        scale = np.broadcast_to(np.asarray(scale, np.float64), (2,))
        if offset is None:
            offset = self.rng.uniform(0, TEX_SIZE, 2)
        self.tex.append(pool.index[tex])
        self.scale.append(scale.copy())
        self.offset.append(np.asarray(offset, np.float64))
        self.tint.append(np.asarray(tint, np.float64))
        self.textured.append(bool(textured))
        self.bombed.append(bool(bombed))
        return len(self.tex) - 1

    def pick(self, category: str, factory):
        """Reuse an item of this category with probability repeat_prob, else make a new one."""
        used = self.used.setdefault(category, [])
        if used and self.rng.random() < self.repeat_prob:
            return used[int(self.rng.integers(len(used)))]
        item = factory()
        used.append(item)
        return item

    def fit(self, tex: str, face: int, lo, hi, tint, textured=True) -> int:
        """A material that maps the whole texture once onto face ``face`` of box (lo, hi)."""
        ua, va = FACE_U_AXIS[face], FACE_V_AXIS[face]
        us, vs = FACE_U_SIGN[face], FACE_V_SIGN[face]
        u0, v0 = min(us * lo[ua], us * hi[ua]), min(vs * lo[va], vs * hi[va])
        su = TEX_SIZE / max(abs(hi[ua] - lo[ua]), 1e-3)
        sv = TEX_SIZE / max(abs(hi[va] - lo[va]), 1e-3)
        return self.add(tex, (su, sv), tint, textured, offset=(-u0 * su, -v0 * sv), bombed=False)

    def arrays(self) -> dict:
        return {"tex": np.array(self.tex, np.int64), "scale": np.array(self.scale),
                "offset": np.array(self.offset), "tint": np.array(self.tint, np.float32),
                "textured": np.array(self.textured, bool), "bombed": np.array(self.bombed, bool)}


def _pale(rng, sat=(0.03, 0.18), val=(0.85, 1.0)) -> np.ndarray:
    hsv = np.uint8([[[rng.integers(0, 180), int(255 * rng.uniform(*sat)), int(255 * rng.uniform(*val))]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0


def _tint_for(rng, tex: str) -> np.ndarray:
    if tex in _GRAY_PHOTOS or tex in ("concrete",):
        return _pale(rng, sat=(0.0, 0.35), val=(0.8, 1.0))
    return np.full(3, rng.uniform(0.85, 1.0))


# --------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# Building generation
# --------------------------------------------------------------------------------------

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


def _build_scene(knobs: dict, seed: int, name: str, style: dict, n_rooms: int) -> Scene:
    rng_layout = _rng(seed, name, "layout")
    rng_mat = _rng(seed, name, "materials")
    rng_furn = _rng(seed, name, "furniture")
    rng_move = _rng(seed, name, "moved")
    height = float(style["height"])
    rooms, walls = _layout(rng_layout, style, n_rooms)
    _add_openings(rng_layout, walls, rooms, style, knobs, height)

    repeat_floor = "scannet" if name.startswith("scannet-") else name  # training scenes share one entry
    M = _Materials(rng_mat, per_floor(knobs["texture_repeat_prob"], repeat_floor))

    def new_wall():
        if rng_mat.random() < knobs["bare_wall_prob"]:
            return M.add("plaster", rng_mat.uniform(100, 200), _pale(rng_mat), False)
        tex = WALLPAPERS[int(rng_mat.integers(len(WALLPAPERS)))]
        return M.add(tex, rng_mat.uniform(*TEX_SCALE.get(tex, DEFAULT_TEX_SCALE)), _tint_for(rng_mat, tex), True)

    def new_floor():
        r = rng_mat.random()
        if r < 0.45:
            return M.add("carpet", rng_mat.uniform(250, 400), _pale(rng_mat, (0.05, 0.3), (0.45, 0.8)), False)
        if r < 0.8:
            return M.add("floor_tiles", rng_mat.uniform(200, 300), _pale(rng_mat, (0.0, 0.2), (0.75, 1.0)), False)
        tex = ("concrete", "wood")[int(rng_mat.integers(2))]
        return M.add(tex, rng_mat.uniform(*TEX_SCALE[tex]), _tint_for(rng_mat, tex), True)

    def new_ceiling():
        if rng_mat.random() < 0.7:
            return M.add("ceiling_tiles", rng_mat.uniform(180, 250), _pale(rng_mat, (0.0, 0.05), (0.95, 1.0)), False)
        return M.add("plaster", 150.0, _pale(rng_mat, (0.0, 0.05), (0.95, 1.0)), False)

    def new_furniture():
        tex = FURNITURE_TEXTURES[int(rng_mat.integers(len(FURNITURE_TEXTURES)))]
        return M.add(tex, rng_mat.uniform(*TEX_SCALE.get(tex, DEFAULT_TEX_SCALE)), _tint_for(rng_mat, tex), True)

    outer_mat = M.add("concrete", 150.0, np.full(3, 0.7), False)
    room_mats, floor_mats, ceil_mats = [], [], []
    for r in rooms:
        base = M.pick("wall", new_wall)
        mats = [base] * 6
        if rng_mat.random() < knobs["accent_wall_prob"]:
            mats[int(rng_mat.integers(4))] = M.pick("wall", new_wall)
        room_mats.append(mats)
        floor_mats.append(M.pick("floor", new_floor))
        ceil_mats.append(M.pick("ceiling", new_ceiling))

    bld = _Builder()
    for ri, r in enumerate(rooms):
        x0, y0, x1, y1 = r["rect"]
        bld.add((x0, y0, -SLAB_T), (x1, y1, 0.0), floor_mats[ri], "floor")
        bld.add((x0, y0, height), (x1, y1, height + SLAB_T), ceil_mats[ri], "ceiling")
    _wall_boxes(bld, walls, rooms, room_mats, outer_mat, height)

    # Furniture and posters.
    weights = {"shelf": 2, "cabinet": 2, "desk": 1.5, "table": 1.5, "crate": 1,
               "pillar": 0.7 if style["pillars"] else 0}
    names = list(weights)
    p = np.array([weights[k] for k in names], np.float64)
    items = []  # dict(kind, room, boxes idx, along, side, fp)
    for ri, r in enumerate(rooms):
        interior = r["interior"]
        ix0, iy0, ix1, iy1 = interior
        area = (ix1 - ix0) * (iy1 - iy0)
        sides = _side_info(walls, ri, rooms)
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
                mat = M.pick(f"furniture:{kind}", new_furniture)
                front = None
                if kind == "shelf":
                    front = M.pick("furniture:bookshelf", lambda: M.add(
                        "bookshelf", rng_furn.uniform(280, 360), np.full(3, rng_furn.uniform(0.85, 1.0)), True))
                idx = [bld.add(lo, hi, mats, kind, item=len(items))
                       for lo, hi, mats in _item_boxes(kind, fp, h, mat, front, _FRONT_FACE.get(side, 0), height)]
                items.append({"kind": kind, "room": ri, "boxes": idx, "along": along, "side": side, "fp": fp})
                break
        # Posters (and whiteboards) on the walls.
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

    lo, hi = np.array(bld.lo), np.array(bld.hi)
    mat = np.array(bld.mat)
    item = np.array(bld.item, np.int64)
    active = np.ones(len(lo), bool)

    # Query-time world: some furniture moved / rotated / removed, some added.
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

    # Ceiling lights: each lights its own room only, with a per-room power.
    rng_light = _rng(seed, name, "lights")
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


def per_floor(value, floor: str):
    """A knob's value on ``floor``: the knob itself, or its entry when it is a dict by floor."""
    if isinstance(value, dict):
        if floor not in value:
            raise ValueError(f"The knob {value!r} has no entry for floor {floor!r}.")
        return value[floor]
    return value


def _knobs(preset) -> dict:
    """Knobs from a preset name, an override dict, or a complete knobs dict."""
    if isinstance(preset, dict) and set(PRESETS["tiny"]) <= set(preset):
        return preset
    return resolve_preset(preset)[1]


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


# --------------------------------------------------------------------------------------
# Cameras and rendering
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------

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


def _pmap(fn, items, workers: int, desc: str):
    """fn over items in order, on a pool of threads (numpy, zlib and JPEG release the GIL).
    Each task's output depends only on its item, so the result does not depend on workers."""
    items = list(items)
    if workers <= 1:
        return [fn(x) for x in tqdm(items, desc=desc, leave=False)]
    with concurrent.futures.ThreadPoolExecutor(workers) as ex:
        return list(tqdm(ex.map(fn, items), total=len(items), desc=desc, leave=False))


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


def _generate_scannet(knobs: dict, seed: int, root: Path, workers: int):
    styles = list(FLOOR_STYLES)
    for k in range(knobs["scannet_scenes"]):
        name = f"scene{k:04d}_00"
        style = {**FLOOR_STYLES[styles[k % 2]], "offset": (0.0, 0.0, 0.0)}
        scene = _build_scene(knobs, seed, f"scannet-{name}", style, knobs["scannet_rooms"])
        poses = _scannet_walk(scene, knobs, _rng(seed, "scannet", name, "walk"))
        base = root / "scannet" / name
        for sub in ("color", "depth", "pose", "intrinsic"):
            (base / sub).mkdir(parents=True, exist_ok=True)
        cw, ch = knobs["scannet_color_size"]
        dw, dh = knobs["scannet_depth_size"]
        cam_c = make_camera(cw, ch, 0.9 * cw)
        cam_d = make_camera(dw, dh, 0.9 * dw)
        (base / "intrinsic" / "intrinsic_color.txt").write_text(_k4(cam_c))
        (base / "intrinsic" / "intrinsic_depth.txt").write_text(_k4(cam_d))
        (base / "intrinsic" / "extrinsic_color.txt").write_text("\n".join(_fmt_matrix(np.eye(4))) + "\n")
        (base / "intrinsic" / "extrinsic_depth.txt").write_text("\n".join(_fmt_matrix(np.eye(4))) + "\n")
        look = {**knobs, "exposure": (0.85, 1.15), "white_balance": 0.03, "gamma": (0.95, 1.05),
                "noise_sigma": 1.5, "blur_sigma": 0.4, "vignetting": 0.1}

        def do_frame(i, scene=scene, poses=poses, base=base, name=name, cam_c=cam_c, cam_d=cam_d,
                     dw=dw, dh=dh, look=look):
            T = poses[i]
            if (base / "pose" / f"{i}.txt").exists():  # written last: the frame is complete
                return
            col = _render(scene, cam_c, T)
            rgb = np.rint(_phone_look(col["rgb"], _rng(seed, "scannet", name, "look", i), look)).astype(np.uint8)
            dep = _render(scene, cam_d, T)
            _, dirs = camera_rays(cam_d, T)
            zdir = (dirs @ T[:3, :3].T)[:, 2].reshape(dh, dw)
            z = dep["depth"] * zdir
            z_mm = np.where(np.isfinite(z), np.clip(np.round(z * 1000), 0, 65535), 0).astype(np.uint16)
            _write_jpg(base / "color" / f"{i}.jpg", rgb, knobs["jpeg_quality"])
            _write_image(base / "depth" / f"{i}.png", z_mm)
            _replace_atomically(base / "pose" / f"{i}.txt", ("\n".join(_fmt_matrix(invert_pose(T))) + "\n").encode())

        _pmap(do_frame, range(len(poses)), workers, f"scannet {name}")


# --------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------

MARKER = "synthetic.json"
PARTIAL_MARKER = "synthetic.partial.json"
RESUME_DIR = ".synthetic-resume"  # per-item by-products of an unfinished run (removed when complete)
_OUTPUTS = ("database", "query", "scannet", "query_poses.txt", "queries_with_intrinsics.txt",
            "query_overlaps.txt", MARKER, PARTIAL_MARKER, RESUME_DIR)


def _marker(name: str, seed: int, knobs: dict) -> dict:
    config = {k: v for k, v in knobs.items()
              if k not in SCAN_KNOBS_OFF or tuple(np.ravel(v)) != tuple(np.ravel(SCAN_KNOBS_OFF[k]))}
    return json.loads(json.dumps({"generator": "hloc_rendernet.datasets.synthetic",
                                  "version": GENERATOR_VERSION, "preset": name, "seed": int(seed),
                                  "config": config}))


def dataset_knobs(output: Path) -> tuple[dict, int]:
    """The knobs and seed a complete generated dataset was made with (from its marker), to rebuild its floors with
    :func:`build_floor`."""
    marker = _read_json(Path(output) / MARKER)
    if not isinstance(marker, dict) or marker.get("generator") != "hloc_rendernet.datasets.synthetic":
        raise FileNotFoundError(f"{Path(output) / MARKER} is missing or not a marker of this generator: "
                                f"{output} is not a complete generated dataset")
    if marker.get("version") != GENERATOR_VERSION:
        raise ValueError(f"{output} was generated by generator version {marker.get('version')}, this is "
                         f"{GENERATOR_VERSION}: its floors cannot be rebuilt; generate it again")
    return {**SCAN_KNOBS_OFF, **marker["config"]}, int(marker["seed"])


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _output_state(output: Path, marker: dict) -> str:
    """empty | complete | ours (stale or partial, same preset and seed) | foreign."""
    if not output.exists() or (output.is_dir() and not any(output.iterdir())):
        return "empty"
    if not output.is_dir():
        return "foreign"
    same = lambda m: (isinstance(m, dict) and m.get("generator") == marker["generator"]  # noqa: E731
                      and m.get("preset") == marker["preset"] and m.get("seed") == marker["seed"])
    done = _read_json(output / MARKER)
    if same(done):
        return "complete" if done == marker else "ours"
    if done is None and same(_read_json(output / PARTIAL_MARKER)):
        return "ours"
    return "foreign"


def _clear(output: Path):
    for name in _OUTPUTS:
        p = output / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def main(output, preset="demo", seed: int = 0, overwrite: bool = False, workers: int | None = None) -> Path:
    """Generate the dataset into ``output`` (returns it); a no-op if it is already there.

    preset: ``tiny`` | ``demo`` | ``benchmark`` | ``inloc``, or a dict of knobs overriding ``base``.
    Refuses to write into a non-empty directory that is not an output of the same
    (preset, seed) unless ``overwrite``; with ``overwrite`` only the generator's own entries
    (database/, query/, scannet/, the root text files and markers) are deleted first.
    workers: rendering threads (default: up to 4 CPU cores); the output does not depend on it.
    """
    workers = min(4, os.cpu_count() or 1) if workers is None else max(1, int(workers))
    output = Path(output)
    name, knobs = resolve_preset(preset)
    marker = _marker(name, seed, knobs)
    state = _output_state(output, marker)
    if state == "complete" and not overwrite:
        logger.info(f"Synthetic dataset ({name}, seed {seed}) already in {output}.")
        return output
    if state == "foreign" and not overwrite:
        raise FileExistsError(
            f"{output} is not empty and is not a synthetic dataset of preset {name!r} with seed {seed}; "
            "choose another directory or pass --overwrite (overwrite=True) to replace the generator's "
            "files in it.")
    # an unfinished run of the very same preset, seed and knobs resumes: each item's files are written atomically
    # and its resume-cache entry after them, so what is cached is complete and identical to a fresh run's
    resume = state == "ours" and not overwrite and _read_json(output / PARTIAL_MARKER) == marker
    if state != "empty" and not resume:
        _clear(output)
    output.mkdir(parents=True, exist_ok=True)
    (output / PARTIAL_MARKER).write_text(json.dumps(marker, indent=1, sort_keys=True) + "\n")
    logger.info(f"{'Resuming' if resume else 'Generating'} the synthetic dataset ({name}, seed {seed}) in {output}.")

    all_queries, all_poses, all_overlaps, counts = [], {}, [], {}
    start = time.perf_counter()
    with _fast_mat_compression():
        for floor in FLOORS:
            scene = build_floor(knobs, seed, floor)
            logger.info(f"{floor}: {len(scene.rooms)} rooms, {int(scene.active.sum())} boxes, "
                        f"{len(scene.scans)} scans")
            names, poses, lines = _generate_floor(scene, knobs, output, workers)
            all_queries += names
            all_poses.update(poses)
            all_overlaps += lines
            counts[floor] = {"scans": [s for s, _ in scene.scans], "queries": len(names)}
            logger.info(f"{floor} done after {time.perf_counter() - start:.0f} s.")
        _generate_scannet(knobs, seed, output, workers)
        logger.info(f"ScanNet sequences done after {time.perf_counter() - start:.0f} s.")
    write_poses(output / "query_poses.txt", all_poses)
    qcam = query_camera()
    write_intrinsics(output / "queries_with_intrinsics.txt", {n: qcam for n in all_queries})
    (output / "query_overlaps.txt").write_text("".join(line + "\n" for line in all_overlaps))
    shutil.rmtree(output / RESUME_DIR, ignore_errors=True)
    (output / MARKER).write_text(json.dumps(marker, indent=1, sort_keys=True) + "\n")
    (output / PARTIAL_MARKER).unlink()
    logger.info(f"Synthetic dataset written to {output}: {counts}")
    return output


def _cli():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--preset", default="demo", choices=sorted(PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--workers", type=int, default=None, help="rendering threads")
    args = parser.parse_args()
    try:
        main(args.output, args.preset, args.seed, args.overwrite, args.workers)
    except FileExistsError as e:
        parser.error(str(e))


if __name__ == "__main__":
    _cli()
