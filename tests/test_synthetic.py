"""The procedural InLoc-layout generator: layout, exactness of XYZcut, determinism."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from hloc_rendernet.datasets import synthetic as S
from hloc_rendernet.datasets.synthetic.scene import _cast_brute
from hloc_rendernet.geometry import camera_center, pixel_rays
from hloc_rendernet.io import read_intrinsics, read_poses

from conftest import TINY_SEED


def _hashes(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _scan_pose(root: Path, floor: str, scan_id: str) -> np.ndarray:
    """P_after_GICP read exactly the way hloc's localize_inloc reads it."""
    path = root / "database/alignments" / floor / f"transformations/DUC_trans_{scan_id}.txt"
    raw_lines = path.read_text().splitlines(keepends=True)
    return np.array([np.fromstring(raw_lines[i], sep=" ") for i in range(7, 11)])


def test_inloc_layout(tiny):
    knobs = S.PRESETS["tiny"]
    w, h = knobs["cutout_size"]
    for floor in S.FLOORS:
        scans = sorted(p.name for p in (tiny / "database/cutouts" / floor).iterdir())
        assert len(scans) == knobs["scans_per_floor"]
        for sid in scans:
            assert len(sid) == 3 and sid.isdigit() and 1 <= int(sid) <= 200
            d = tiny / "database/cutouts" / floor / sid
            expected = {f"DUC_cutout_{sid}_{yaw}_{pitch}.jpg" for yaw in range(0, 360, 30) for pitch in (-30, 0, 30)}
            assert {p.name for p in d.glob("*.jpg")} == expected
            assert {p.name for p in d.glob("*.jpg.mat")} == {n + ".mat" for n in expected}
            assert cv2.imread(str(d / f"DUC_cutout_{sid}_150_-30.jpg")).shape == (h, w, 3)
            P = _scan_pose(tiny, floor, sid)
            assert P.shape == (4, 4)
            np.testing.assert_allclose(P[:3, :3] @ P[:3, :3].T, np.eye(3), atol=1e-9)
            np.testing.assert_allclose(P[3], [0, 0, 0, 1])
    assert (tiny / S.MARKER).exists() and not (tiny / S.PARTIAL_MARKER).exists()
    marker = json.loads((tiny / S.MARKER).read_text())
    assert (marker["preset"], marker["seed"], marker["version"]) == ("tiny", TINY_SEED, S.GENERATOR_VERSION)


def test_queries_and_ground_truth(tiny):
    n = S.PRESETS["tiny"]["queries_per_floor"]
    names = [f"{floor}_IMG_{i:04d}.JPG" for floor in S.FLOORS for i in range(1, n + 1)]
    assert sorted(p.name for p in (tiny / "query/iphone7").iterdir()) == sorted(names)
    img = cv2.imread(str(tiny / "query/iphone7" / names[0]))
    assert img.shape == (3024, 4032, 3)
    lines = (tiny / "queries_with_intrinsics.txt").read_text().splitlines()
    assert lines[0] == "query/iphone7/DUC1_IMG_0001.JPG SIMPLE_PINHOLE 4032 3024 3136 2016 1512"
    cams = read_intrinsics(tiny / "queries_with_intrinsics.txt")
    assert list(cams) == [f"query/iphone7/{n}" for n in names]
    poses = read_poses(tiny / "query_poses.txt")
    assert list(poses) == names
    for floor in S.FLOORS:
        scene = S.build_floor("tiny", TINY_SEED, floor)
        scan_xy = np.array([T[:2, 3] for _, T in scene.scans])
        for i, T in enumerate(scene.query_poses()):
            np.testing.assert_allclose(poses[f"{floor}_IMG_{i + 1:04d}.JPG"], T, atol=1e-8)
            c = camera_center(T)
            assert np.linalg.norm(scan_xy - c[:2], axis=1).min() >= 0.8 * S.PRESETS["tiny"]["query_min_scan_dist"]
            assert 1.2 <= c[2] <= 1.8
    overlaps = [line.split() for line in (tiny / "query_overlaps.txt").read_text().splitlines()]
    assert overlaps
    for q, db, ov in overlaps:
        assert q in cams and (tiny / db).exists() and db.startswith(f"database/cutouts/{q.split('/')[-1][:4]}/")
        assert 0.05 <= float(ov) <= 1.0
    assert {o[0] for o in overlaps} == set(cams)  # every query is seen by some cutout


def test_scannet_layout(tiny):
    base = tiny / "scannet/scene0000_00"
    n = S.PRESETS["tiny"]["scannet_frames"]
    cw, ch = S.PRESETS["tiny"]["scannet_color_size"]
    dw, dh = S.PRESETS["tiny"]["scannet_depth_size"]
    assert len(list((base / "color").glob("*.jpg"))) == n
    color = cv2.imread(str(base / "color/0.jpg"))
    depth = cv2.imread(str(base / "depth/0.png"), cv2.IMREAD_UNCHANGED)
    assert color.shape == (ch, cw, 3)
    assert depth.dtype == np.uint16 and depth.shape == (dh, dw) and depth.max() > 500
    pose = np.loadtxt(base / f"pose/{n - 1}.txt")
    assert pose.shape == (4, 4)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
    K = np.loadtxt(base / "intrinsic/intrinsic_depth.txt")
    assert K.shape == (4, 4) and np.isclose(K[0, 2], dw / 2 - 0.5)  # ScanNet's (OpenCV) convention
    assert np.loadtxt(base / "intrinsic/intrinsic_color.txt").shape == (4, 4)
    from hloc_rendernet.datasets.scannet import ScanNetScene
    camera = ScanNetScene(base).view(0).camera  # read back in COLMAP's convention: centred
    assert np.allclose(camera["params"][-2:], [cw / 2, ch / 2])
    # The walk moves ~scannet_step between frames.
    c0, c1 = np.loadtxt(base / "pose/0.txt")[:3, 3], np.loadtxt(base / "pose/1.txt")[:3, 3]
    assert 0.1 < np.linalg.norm(c1[:2] - c0[:2]) < 0.6


def test_xyzcut_exact_and_nan_only_where_no_hit(tiny):
    cam = S.cutout_camera("tiny")
    w, h = cam["width"], cam["height"]
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    uv = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    n_nan = 0
    for floor in S.FLOORS:
        scene = S.build_floor("tiny", TINY_SEED, floor)
        for sid, T in scene.scans:
            P = _scan_pose(tiny, floor, sid)
            np.testing.assert_allclose(P, T, atol=1e-9)
            for yaw, pitch in ((0, -30), (150, 0), (330, 30), (240, 0)):
                path = tiny / S.cutout_name(floor, sid, yaw, pitch)
                mat = scipy.io.loadmat(str(path) + ".mat")
                xyz, rgb = mat["XYZcut"], mat["RGBcut"]
                assert xyz.dtype == np.float64 and xyz.shape == (h, w, 3)
                assert rgb.dtype == np.uint8 and rgb.shape == (h, w, 3)
                jpg = cv2.imread(str(path))[..., ::-1]
                assert np.abs(jpg.astype(float) - rgb).mean() < 6  # RGBcut is the JPEG's content
                world = xyz.reshape(-1, 3) @ P[:3, :3].T + P[:3, 3]
                pose = S.cutout_pose(P, yaw, pitch)
                dirs = pixel_rays(cam, uv) @ pose[:3, :3]  # camera -> world
                out = scene.raycast(P[:3, 3], dirs)
                nan = np.isnan(world).any(1)
                assert np.array_equal(nan, ~np.isfinite(out["depth"]))
                assert np.array_equal(nan, np.isnan(world).all(1))
                assert np.abs(world[~nan] - out["points"][~nan]).max() < 1e-3
                n_nan += nan.sum()
    assert n_nan > 0  # the tiny preset has windows: some rays leave the building


def test_mat_header_is_fixed(tiny):
    mats = sorted((tiny / "database/cutouts").rglob("*.jpg.mat"))[:3]
    headers = {m.read_bytes()[:116] for m in mats}
    assert len(headers) == 1 and b"Created on" not in headers.pop()


def test_culled_raycast_equals_brute_force():
    scene = S.build_floor("tiny", 0, "DUC1")
    rng = np.random.default_rng(0)
    o = scene.scans[0][1][:3, 3]
    d = rng.normal(size=(3000, 3))
    out = scene.raycast(o, d)
    lo, hi, _, ids = scene.boxes()
    t, k, _ = _cast_brute(np.broadcast_to(o, d.shape), d / np.linalg.norm(d, axis=1, keepdims=True), lo, hi)
    np.testing.assert_allclose(out["depth"], t, rtol=1e-9)
    assert np.array_equal(out["box_id"], np.where(k >= 0, ids[k], -1))
    # Several origins agree too.
    o2 = o + rng.uniform(-0.2, 0.2, (5, 3))[rng.integers(5, size=3000)]  # grouped by origin
    t2, _, _ = _cast_brute(o2, d / np.linalg.norm(d, axis=1, keepdims=True), lo, hi)
    np.testing.assert_allclose(scene.raycast(o2, d)["depth"], t2, rtol=1e-9)


def test_render_view_api():
    scene = S.build_floor("tiny", 0, "DUC2")
    cam = S.cutout_camera("tiny")
    sid, T = scene.scans[0]
    rgb, xyz = S.render_view(scene, cam, S.cutout_pose(T, 90, 0))
    assert rgb.shape == (cam["height"], cam["width"], 3) and rgb.dtype == np.uint8
    assert xyz.shape == (cam["height"], cam["width"], 3) and xyz.dtype == np.float64
    assert rgb.std() > 5  # not a blank image
    _, xyz_moved = S.render_view(scene, cam, S.cutout_pose(T, 90, 0), moved=True)
    assert xyz_moved.shape == xyz.shape
    assert np.all(scene.lo[:, 0] >= 90.0)  # DUC2 is shifted by +100 m in x
    assert np.all(S.build_floor("tiny", 0, "DUC1").hi[:, 0] < 90.0)


@pytest.mark.slow
def test_same_seed_same_bytes_and_noop(tiny, tmp_path):
    """Every file (JPEGs, .mat with their header, PNGs, text) is byte-identical."""
    again = S.main(tmp_path / "again", "tiny", seed=TINY_SEED, workers=1)  # thread count changes nothing
    assert _hashes(again) == _hashes(tiny)
    mtime = (tiny / S.MARKER).stat().st_mtime_ns
    assert S.main(tiny, "tiny", seed=TINY_SEED) == tiny  # complete: returns at once
    assert (tiny / S.MARKER).stat().st_mtime_ns == mtime


@pytest.mark.slow
def test_refuses_foreign_dirs_and_overwrite_keeps_user_files(tiny, tmp_path):
    with pytest.raises(FileExistsError):
        S.main(tiny, "tiny", seed=1)  # a complete dataset of another seed
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        S.main(user, "tiny", seed=1)
    assert sorted(p.name for p in user.iterdir()) == ["notes.txt"]
    S.main(user, "tiny", seed=1, overwrite=True)
    assert (user / "notes.txt").read_text() == "mine"
    h0, h1 = _hashes(tiny), _hashes(user)
    assert (user / S.MARKER).exists()
    assert h0["query_poses.txt"] != h1["query_poses.txt"]
    common = sorted(k for k in set(h0) & set(h1) if k.lower().endswith((".jpg", ".mat", ".png")))
    assert common
    assert sum(h0[k] != h1[k] for k in common) > 0.9 * len(common)


def test_pipeline_fill_holes_reaches_the_training_conf(tmp_path, monkeypatch):
    """pipelines.synthetic --fill_holes R: the preset's training overrides plus render.fill_holes (the checkpoint
    then carries it to the virtual database and PR); 0 leaves the preset's overrides as they are."""
    from pipelines import synthetic as pipeline
    assert pipeline.train_overrides("inloc") == pipeline.TRAIN["inloc"]
    filled = pipeline.train_overrides("inloc", 2)
    assert filled["render"] == {"fill_holes": 2} and filled["finetune"] == pipeline.TRAIN["inloc"]["finetune"]
    assert "render" not in pipeline.TRAIN["inloc"]  # the preset's dict is not changed
    with pytest.raises(ValueError, match="fill_holes must be 0 .* not -1"):
        pipeline.train_overrides("demo", -1)
    seen = {}
    monkeypatch.setattr(pipeline.synthetic, "main", lambda data, **kw: data)
    monkeypatch.setattr(pipeline.rendernet, "run", lambda data, outputs, **kw: seen.update(kw) or {})
    pipeline.run("demo", 0, tmp_path, rows=("VA (RenderImageNet)",), fill_holes=3)
    assert seen["train_overrides"] == {"render": {"fill_holes": 3}} and seen["rows"] == ("VA (RenderImageNet)",)
