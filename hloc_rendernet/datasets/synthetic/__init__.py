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

so that the code that reads the real InLoc (and ScanNet) runs unchanged on it. The ``sequences`` preset writes only
training sequences, at scale (``DIR/scannet/`` and the marker; see "The sequences preset" below).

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
    write (or find) the dataset; ``preset`` is a name or a dict of knobs with ``base`` (``INLOC_PRESETS`` are the
    names that write an InLoc-layout dataset).
``sequence_building(knobs, seed, k) -> (Scene, knobs)``
    the building of training sequence k of the ``sequences`` preset, and the knobs drawn for it.
``build_floor(preset, seed, floor) -> Scene``
    the floor's geometry; ``scene.raycast(origins, dirs, moved=False)`` ->
    dict(depth, points, colors, box_id, face, material); ``scene.scans`` = [(scan_id,
    world_from_scan)]; ``scene.query_poses()`` = [cam_from_world]; ``moved=True`` is the
    query-time world (furniture moved).
``render_view(scene, camera, cam_from_world, moved=False) -> (rgb, xyz_world)``
``cutout_camera(preset)``, ``cutout_pose(world_from_scan, yaw, pitch)``, ``cutout_name(...)``,
``query_camera()``, ``render_query(scene, i)``, ``camera_rays(camera, cam_from_world)``.

Modules: ``presets`` (the knobs, conventions and seeded random streams), ``textures`` (texture pool, materials),
``scene`` (``Scene`` and its ray casting), ``layout`` (a floor's rooms, walls, furniture, lights and scans),
``cameras`` (cameras, rendering, query poses, overlaps), ``writers`` (the files of a floor and of the ScanNet
sequences), ``sequences`` (the ``sequences`` preset's buildings and its scene-by-scene generation in worker
processes), ``generate`` (marker, resume, ``main`` and the command line).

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
The sequences preset (its own knobs; each a number or a (min, max) range drawn per scene)
    sequences_only          no floors, cutouts or queries: only DIR/scannet/.
    scannet_rooms           rooms along the corridor of a scene's building (integers).
    room_size, corridor_width
                            metres; a building's rooms are 0.75 - 1.25 times its drawn width and 0.85 - 1.15 times
                            its drawn depth, its corridor 0.9 - 1.1 times its drawn width.
    storey_height           metres, on a 5 cm grid without the floor styles' 2.7 and 3.0 m.
    room_door_prob, pillar_prob
                            doors between neighbouring rooms; pillars in the large rooms.
    furniture_density, poster_density, window_prob, bare_wall_prob, accent_wall_prob, texture_repeat_prob
                            as above, drawn per scene.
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
  25 m^2 or so of room floor (DUC1 1,059 m^2 on seed 0, DUC2 742 m^2 with its 50 small rooms): with fewer
  scans per area, too little of DUC2's free floor is 2 m from every scan to place its queries as InLoc's are
  (docs/inloc.md). Cutouts are 512 x 384 (InLoc's are 1600 x 1200): generation, extraction and disk scale
  with the pixels, and the queries are resized to 640 px for XFeat anyway.
- Retrieval ambiguity as InLoc has it: DUC1 and DUC2 are university floors of many alike offices along
  corridors with the same furniture, posters and wall finishes in many rooms. ``rooms_per_floor`` 20 (DUC1's
  large rooms) and 50 (DUC2's small ones) along one corridor; ``texture_repeat_prob`` 0.9 on DUC1, 0.45 on
  DUC2 (0.6 for the training sequences, 0.35 in the other presets): most materials and posters recur in other
  rooms. Tuned with the Baseline and the oracle row only, on seed 0 (docs/inloc.md has the measurements): at
  0.6 on both floors, DUC1's large rooms were still told apart by their materials, while DUC2's 50 small rooms
  are alike by their size already.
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

The sequences preset
--------------------
Training data at scale for RenderNet's pretraining (the paper pretrains on ScanNet): ``scannet_scenes`` 40 walks of
``scannet_frames`` 100 frames (640 x 480 colour, 320 x 240 depth, ~0.3 m apart), each through a building of its own,
in the layout ``datasets.scannet`` and the trainer read (``data.scannet_dir: DIR/scannet``, or ``data.synthetic:
{preset: sequences, seed: N}`` to generate it there). Without the InLoc database and queries, the other presets'
cost is not paid for sequences that do not need it. The buildings are never a benchmark's: every building of an
InLoc-layout preset, of any seed, has a storey height of 3.0 or 2.7 m (the two floor styles) and a sequence
building never has (and draws from random streams of its own; module ``sequences``). Scene k depends only on the
seed and the other knobs, so the scenes are made by worker processes (``--workers``, one scene each: the scenes
share nothing, and processes are not bound by the GIL as the renderer's threads are), a killed run resumes at the
frames it had not written, and asking for more scenes (``--scenes``) keeps the ones written.
"""

from .cameras import (camera_rays, cutout_camera, cutout_name, cutout_pose, query_camera, query_points, render_query,
                      render_view, view_overlap)
from .generate import MARKER, PARTIAL_MARKER, dataset_knobs, main
from .layout import build_floor
from .presets import (CUTOUT_PITCHES, CUTOUT_YAWS, FLOORS, GENERATOR_VERSION, INLOC_PRESETS, PRESETS, QUERY_DIR,
                      SCAN_KNOBS_OFF, per_floor, resolve_preset)
from .scene import Scene
from .sequences import sequence_building
from .writers import RESUME_DIR, scan_measurement

__all__ = ["CUTOUT_PITCHES", "CUTOUT_YAWS", "FLOORS", "GENERATOR_VERSION", "INLOC_PRESETS", "MARKER",
           "PARTIAL_MARKER", "PRESETS", "QUERY_DIR", "RESUME_DIR", "SCAN_KNOBS_OFF", "Scene", "build_floor",
           "camera_rays", "cutout_camera", "cutout_name", "cutout_pose", "dataset_knobs", "main", "per_floor",
           "query_camera", "query_points", "render_query", "render_view", "resolve_preset", "scan_measurement",
           "sequence_building", "view_overlap"]
