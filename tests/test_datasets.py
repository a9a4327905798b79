"""Dataset readers on tiny fixtures: InLoc cutouts ray-cast into a box room, ScanNet exports."""

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from hloc_rendernet.datasets import cutout_poses
from hloc_rendernet.datasets import inloc as inloc_mod
from hloc_rendernet.datasets.inloc import InLocDataset, image_size, parse_cutout_name
from hloc_rendernet.datasets.scannet import ScanNetScene, list_scenes
from hloc_rendernet.geometry import (camera_matrix, look_at_rotation, pose_matrix, project, transform_points)
from hloc_rendernet.io import FormatError, write_intrinsics

W, H = 64, 48
BOX = np.array([[-4.0, -3.0, 0.0], [5.0, 4.0, 3.0]])  # room bounds in the scan frame


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def rot_x(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


P_SCAN = {"024": pose_matrix(rot_z(40) @ rot_x(3), [10.0, -5.0, 2.0]),
          "025": pose_matrix(rot_z(-75), [-3.0, 7.0, 0.5])}


def raycast_box(K, cam_from_scan, width=W, height=H):
    """XYZcut (H, W, 3) of a camera inside BOX: xyz[v, u] on the ray of hloc pixel (u, v)."""
    R, t = cam_from_scan[:3, :3], cam_from_scan[:3, 3]
    c = -R.T @ t
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # scan frame, z_cam = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hit = np.where(rays > 0, (BOX[1] - c) / rays, (BOX[0] - c) / rays)
    t_hit = np.where(np.isfinite(t_hit) & (t_hit > 0), t_hit, np.inf).min(-1)
    return c + t_hit[..., None] * rays


def write_cutout(root, floor, scan, yaw, pitch, K, center=(0.3, -0.2, 1.5), width=W, height=H, nan_patch=True):
    """Writes the JPG and .jpg.mat of one cutout; returns (name, cam_from_scan, xyz)."""
    R = look_at_rotation(yaw, pitch)
    cam_from_scan = pose_matrix(R, -R @ np.asarray(center))
    xyz = raycast_box(K, cam_from_scan, width, height)
    if nan_patch:
        xyz[10:15, 20:30] = np.nan
    name = f"database/cutouts/{floor}/{scan}/DUC_cutout_{scan}_{yaw}_{pitch}.jpg"
    path = Path(root) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = (np.nan_to_num(xyz) * 40 % 255).astype(np.uint8)
    cv2.imwrite(str(path), rgb)
    scipy.io.savemat(str(path) + ".mat", {"RGBcut": rgb, "XYZcut": xyz})
    return name, cam_from_scan, xyz


def write_alignment(root, floor, scan, P=None, lines=None):
    path = Path(root) / f"database/alignments/{floor}/transformations/DUC_trans_{scan}.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    if lines is None:
        P = P_SCAN[scan] if P is None else P
        lines = [f"{scan}", "", "P:", "1 0 0 0", "0 1 0 0", "0 0 1 0", "P_after_GICP:"]
        lines += [" ".join(f"{x:.17g}" for x in row) for row in P] + [""]
    path.write_text("\n".join(lines) + "\n")
    return path


K_SQUARE = np.array([[50.0, 0, 32.3], [0, 50.0, 23.8], [0, 0, 1]])
K_RECT = np.array([[50.0, 0, 31.6], [0, 53.0, 24.4], [0, 0, 1]])


@pytest.fixture
def dataset_dir(tmp_path):
    root = tmp_path / "inloc"
    truth = {}
    for floor, scan, K in (("DUC1", "024", K_SQUARE), ("DUC2", "025", K_RECT)):
        for yaw, pitch in ((0, 0), (30, 0), (210, -30), (300, 30)):
            name, T, xyz = write_cutout(root, floor, scan, yaw, pitch, K)
            truth[name] = (K, T, xyz)
        write_alignment(root, floor, scan)
    qdir = root / "query/iphone7"
    qdir.mkdir(parents=True)
    cv2.imwrite(str(qdir / "IMG_0001.JPG"), np.zeros((302, 403, 3), np.uint8))
    cv2.imwrite(str(qdir / "IMG_0002.jpg"), np.zeros((30, 40, 3), np.uint8))
    (qdir / "notes.txt").write_text("not an image")
    return root, truth


def test_names_and_discovery(dataset_dir):
    root, truth = dataset_dir
    (root / "database/cutouts/DUC1/024/readme_cutout.jpg").write_bytes(b"")  # not a cutout name: skipped
    ds = InLocDataset(root)
    assert ds.database_names() == sorted(truth)
    assert ds.floors() == ["DUC1", "DUC2"]
    assert all(n.startswith("database/cutouts/DUC2/025/") for n in ds.database_names(["DUC2"]))
    assert len(ds.database_names("DUC1")) == 4
    assert ds.scans() == [("DUC1", "024"), ("DUC2", "025")]
    assert ds.query_names() == ["query/iphone7/IMG_0001.JPG", "query/iphone7/IMG_0002.jpg"]
    assert parse_cutout_name("database/cutouts/DUC1/024/DUC_cutout_024_210_-30.jpg") == ("DUC1", "024", "DUC", 210, -30)
    with pytest.raises(ValueError, match="unknown floors"):
        ds.database_names(["DUC3"])


def _check_pose(ds, name, K, cam_from_scan, xyz, model):
    camera, cam_from_world, rmse = ds.cutout_pose(name)
    P = ds.scan_alignment(name)
    assert camera["model"] == model and (camera["width"], camera["height"]) == (W, H)
    assert np.allclose(camera_matrix(camera), K, atol=1e-6)
    assert rmse < 1e-3
    assert np.abs(cam_from_world - cam_from_scan @ np.linalg.inv(P)).max() < 1e-4
    world = ds.world_xyz(name)
    assert np.allclose(world, transform_points(P, xyz), equal_nan=True)
    valid = np.isfinite(world).all(-1)
    v, u = np.nonzero(valid)
    uv, depth = project(world[valid], camera, cam_from_world)
    assert np.abs(uv - np.stack([u, v], -1)).max() < 1e-3 and (depth > 0).all()


def test_cutout_pose_square_pixels(dataset_dir):
    root, truth = dataset_dir
    ds = InLocDataset(root)
    for name in ds.database_names("DUC1"):
        _check_pose(ds, name, *truth[name], "SIMPLE_PINHOLE")


def test_cutout_pose_rectangular_pixels(dataset_dir):
    root, truth = dataset_dir
    ds = InLocDataset(root)
    name = ds.database_names("DUC2")[0]
    _check_pose(ds, name, *truth[name], "PINHOLE")


def test_database_view(dataset_dir):
    root, truth = dataset_dir
    ds = InLocDataset(root)
    name = ds.database_names()[1]
    view = ds.database_view(name)
    assert view.name == name and view.image_path == root / name
    assert np.abs(view.cam_from_world - ds.cutout_pose(name)[1]).max() == 0
    assert np.allclose(view.world_xyz(), ds.world_xyz(name), equal_nan=True)
    views = ds.database_views(floors=["DUC2"])
    assert [v.name for v in views] == ds.database_names("DUC2")


def test_pose_cache(dataset_dir, tmp_path, monkeypatch):
    root, truth = dataset_dir
    cache = tmp_path / "outputs"
    ds = InLocDataset(root, cache_dir=cache)
    ds.precompute_poses()
    expected = {n: ds.cutout_pose(n) for n in ds.database_names()}
    assert (cache / "inloc-cutout-poses.json").exists()

    def fail(*args, **kwargs):
        raise AssertionError("XYZcut read although the pose is cached")
    monkeypatch.setattr(inloc_mod, "read_xyzcut", fail)
    ds2 = InLocDataset(root, cache_dir=cache)
    for n, (camera, T, rmse) in expected.items():
        camera2, T2, rmse2 = ds2.cutout_pose(n)
        assert camera2 == camera and np.allclose(T2, T) and rmse2 == rmse
    # A rewritten .mat invalidates its entry.
    name = ds.database_names()[0]
    mat = ds.mat_path(name)
    os.utime(mat, ns=(mat.stat().st_atime_ns, mat.stat().st_mtime_ns + 10**9))
    with pytest.raises(AssertionError, match="cached"):
        InLocDataset(root, cache_dir=cache).cutout_pose(name)


def test_pose_cache_sees_what_another_dataset_object_wrote(dataset_dir, tmp_path, monkeypatch):
    root, _ = dataset_dir
    early = InLocDataset(root, cache_dir=tmp_path)  # made before the cache file exists
    writer = InLocDataset(root, cache_dir=tmp_path)
    writer.precompute_poses()
    expected = {n: writer.cutout_pose(n) for n in writer.database_names()}

    def fail(*args, **kwargs):
        raise AssertionError("XYZcut read although the pose is cached")
    monkeypatch.setattr(inloc_mod, "read_xyzcut", fail)
    for n, (camera, T, rmse) in expected.items():
        camera2, T2, rmse2 = early.cutout_pose(n)
        assert camera2 == camera and np.allclose(T2, T) and rmse2 == rmse


def test_planar_cutout_borrows_scan_intrinsics(dataset_dir):
    root, truth = dataset_dir
    # Half a metre from the wall x = 5, looking at it: every valid pixel is on one plane.
    name, T, xyz = write_cutout(root, "DUC1", "024", 0, 0, K_SQUARE, center=(4.5, 0.0, 1.5), nan_patch=False)
    assert name in truth  # replaces the cutout at yaw 0, pitch 0 of scan 024
    assert np.allclose(xyz[..., 0], 5.0)
    ds = InLocDataset(root)
    with pytest.raises(cutout_poses.DegenerateGeometryError):
        cutout_poses.fit_camera(ds.load_xyzcut(name))
    camera, cam_from_world, rmse = ds.cutout_pose(name)
    assert rmse < 1e-3
    assert np.allclose(camera_matrix(camera), K_SQUARE, atol=1e-6)
    assert np.abs(cam_from_world - T @ np.linalg.inv(ds.scan_alignment(name))).max() < 1e-4


def test_query_cameras(dataset_dir):
    root, _ = dataset_dir
    ds = InLocDataset(root)
    q1, q2 = ds.query_names()
    cam = ds.query_view(q1).camera
    assert cam == {"model": "SIMPLE_PINHOLE", "width": 403, "height": 302,
                   "params": [pytest.approx(3136.0 * 403 / 4032), 201.5, 151.0]}
    assert ds.query_view(q1).cam_from_world is None and ds.query_view(q1).xyz_loader is None
    write_intrinsics(root / "queries_with_intrinsics.txt",
                     {q2: {"model": "PINHOLE", "width": 40, "height": 30, "params": [35.0, 36.0, 20.5, 14.5]}})
    ds = InLocDataset(root)
    assert ds.query_view(q2).camera["params"] == [35.0, 36.0, 20.5, 14.5]
    assert ds.query_view(q1).camera["params"][0] == pytest.approx(3136.0 * 403 / 4032)  # not listed: rule
    write_intrinsics(root / "queries_with_intrinsics.txt",
                     {q2: {"model": "SIMPLE_PINHOLE", "width": 80, "height": 60, "params": [35.0, 40, 30]}})
    with pytest.raises(FormatError, match="queries_with_intrinsics.txt.*80 x 60"):
        InLocDataset(root).query_view(q2)
    assert [v.name for v in ds.query_views()] == [q1, q2]


def test_image_size_exif_orientation(tmp_path):
    Image = pytest.importorskip("PIL.Image")
    path = tmp_path / "rotated.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees on display
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(path, exif=exif)
    assert image_size(path) == (30, 40)
    assert cv2.imread(str(path)).shape[:2] == (40, 30)  # what hloc reads
    with pytest.raises(FileNotFoundError, match="nothing.jpg"):
        image_size(tmp_path / "nothing.jpg")
    (tmp_path / "bad.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(FormatError, match="bad.jpg"):
        image_size(tmp_path / "bad.jpg")


# ------------------------------------------------------------------------------------------
# InLoc errors: each names the file and the problem


def test_inloc_missing_root_and_no_cutouts(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        InLocDataset(tmp_path / "nowhere")
    (tmp_path / "empty/database/cutouts").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"glob .*database/cutouts/\*/\*/\*_cutout_\*"):
        InLocDataset(tmp_path / "empty").database_names()
    with pytest.raises(FileNotFoundError, match="query/iphone7"):
        InLocDataset(tmp_path / "empty").query_names()


@pytest.mark.parametrize("problem, error, message", [
    ("missing", FileNotFoundError, "not found"),
    ("truncated", FormatError, "not a readable MATLAB file"),
    ("corrupt", FormatError, "not a readable MATLAB file"),
    ("no_xyzcut", FormatError, r"no variable 'XYZcut' \(has \['RGBcut'\]\)"),
    ("wrong_shape", FormatError, r"shape \(48, 64, 2\), expected \(H, W, 3\)"),
    ("wrong_size", FormatError, "XYZcut is 32 x 24 .* is 64 x 48"),
    ("few_valid", FormatError, "only 5 valid pixels"),
])
def test_inloc_bad_mat(dataset_dir, problem, error, message):
    root, truth = dataset_dir
    ds = InLocDataset(root)
    name = ds.database_names()[0]
    mat = ds.mat_path(name)
    xyz = truth[name][2]
    if problem == "missing":
        mat.unlink()
    elif problem == "truncated":
        mat.write_bytes(mat.read_bytes()[: mat.stat().st_size // 2])
    elif problem == "corrupt":
        mat.write_bytes(np.random.default_rng(0).bytes(4000))
    elif problem == "no_xyzcut":
        scipy.io.savemat(str(mat), {"RGBcut": np.zeros((H, W, 3), np.uint8)})
    elif problem == "wrong_shape":
        scipy.io.savemat(str(mat), {"XYZcut": xyz[..., :2]})
    elif problem == "wrong_size":
        scipy.io.savemat(str(mat), {"XYZcut": xyz[::2, ::2]})
    elif problem == "few_valid":
        few = np.full_like(xyz, np.nan)
        few[0, :5] = xyz[0, :5]
        scipy.io.savemat(str(mat), {"XYZcut": few})
    with pytest.raises(error, match=message) as info:
        ds.cutout_pose(name)
    assert str(mat) in str(info.value)
    if problem != "few_valid":
        with pytest.raises(error, match=message):
            ds.world_xyz(name)


@pytest.mark.parametrize("problem, error, message", [
    ("missing", FileNotFoundError, "scan alignment file not found"),
    ("short", FormatError, "10 lines, expected at least 11"),
    ("non_numeric", FormatError, r":9: non-numeric P_after_GICP"),
    ("not_4x4", FormatError, r":10: P_after_GICP row has 3 values, expected 4"),
    ("last_row", FormatError, "last row"),
    ("not_rigid", FormatError, "not a rigid"),
])
def test_inloc_bad_alignment(dataset_dir, problem, error, message):
    root, _ = dataset_dir
    ds = InLocDataset(root)
    name = ds.database_names()[0]
    path = ds.alignment_path(name)
    lines = path.read_text().splitlines()
    if problem == "missing":
        path.unlink()
    elif problem == "short":
        path.write_text("\n".join(lines[:10]) + "\n")
    elif problem == "non_numeric":
        lines[8] = "0 1 zero 0"
    elif problem == "not_4x4":
        lines[9] = "0 0 1"
    elif problem == "last_row":
        lines[10] = "0 0 1 1"
    elif problem == "not_rigid":
        lines[7] = "2 0 0 0"
    if problem not in ("missing", "short"):
        path.write_text("\n".join(lines) + "\n")
    with pytest.raises(error, match=message) as info:
        ds.cutout_pose(name)
    assert str(path) in str(info.value)


# ------------------------------------------------------------------------------------------
# ScanNet

SCANNET_K = np.array([[55.0, 0, 31.7], [0, 56.0, 23.9], [0, 0, 1]])  # pixel-index convention


def write_matrix(path, M):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, M)


def make_scene(root, ids=(0, 2, 10), invalid=(3,)):
    scene = root / "scene0000_00"
    K4 = np.eye(4)
    K4[:3, :3] = SCANNET_K
    write_matrix(scene / "intrinsic/intrinsic_color.txt", K4)
    Kd = np.eye(4)
    Kd[:3, :3] = SCANNET_K * [[0.5], [0.5], [1]]
    write_matrix(scene / "intrinsic/intrinsic_depth.txt", Kd)
    (scene / "color").mkdir()
    (scene / "depth").mkdir()
    poses = {}
    rng = np.random.default_rng(0)
    for i in list(ids) + list(invalid):
        cv2.imwrite(str(scene / f"color/{i}.jpg"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
        depth = rng.integers(500, 4000, (24, 32)).astype(np.uint16)
        depth[:3, :4] = 0
        cv2.imwrite(str(scene / f"depth/{i}.png"), depth)
        R = look_at_rotation(37 * i, 5 - i)
        T = pose_matrix(R.T, [i, 2 - i, 1.4])  # camera-to-world
        if i in invalid:
            T = np.full((4, 4), -np.inf)
        write_matrix(scene / f"pose/{i}.txt", T)
        poses[i] = T
    return scene, poses


def test_scannet_views_and_xyz(tmp_path):
    scene_dir, poses = make_scene(tmp_path)
    scene = ScanNetScene(scene_dir)
    assert scene.frame_ids() == [0, 2, 10]  # numeric order, -inf pose of frame 3 skipped
    assert [s.name for s in list_scenes(tmp_path)] == ["scene0000_00"]
    for i in scene.frame_ids():
        view = scene.view(i)
        assert view.name == f"scene0000_00/color/{i}.jpg" and view.image_path == scene_dir / f"color/{i}.jpg"
        assert view.camera == {"model": "PINHOLE", "width": 64, "height": 48, "params": [55.0, 56.0, 32.2, 24.4]}
        assert np.allclose(view.cam_from_world, np.linalg.inv(poses[i]))
        xyz = view.world_xyz()
        assert xyz.shape == (48, 64, 3)
        raw = cv2.imread(str(scene_dir / f"depth/{i}.png"), cv2.IMREAD_UNCHANGED)
        depth = np.repeat(np.repeat(raw, 2, 0), 2, 1) / 1000.0  # nearest upsampling by 2
        missing = depth == 0
        assert np.isnan(xyz[missing]).all() and np.isfinite(xyz[~missing]).all()
        v, u = np.nonzero(~missing)
        uv, z = project(xyz[~missing], view.camera, view.cam_from_world)
        assert np.abs(uv - np.stack([u, v], -1)).max() < 1e-6
        assert np.allclose(z, depth[~missing])
        # ScanNet's own convention: u = fx X / Z + cx on pixel indices.
        Xc = transform_points(view.cam_from_world, xyz[~missing])
        assert np.allclose(Xc[:, :2] / Xc[:, 2:] @ np.diag([55.0, 56.0]) + [31.7, 23.9], np.stack([u, v], -1))
    assert scene.depth_camera()["width"] == 32
    with pytest.raises(KeyError, match="frame 3"):
        scene.view(3)


@pytest.mark.parametrize("problem, error, message", [
    ("missing_dir", FileNotFoundError, "scene folder not found"),
    ("missing_intrinsic", FileNotFoundError, "intrinsic_color.txt"),
    ("malformed_intrinsic", FormatError, "intrinsic_color.txt: expected a 4 x 4 matrix"),
    ("depth_8bit", FormatError, "2.png: depth must be a single-channel 16-bit PNG"),
    ("color_missing", FileNotFoundError, "colour frame missing for depth frame 2.*color/2.jpg"),
    ("malformed_pose", FormatError, "pose/10.txt: non-numeric"),
    ("not_rigid_pose", FormatError, "pose/10.txt: not a rigid"),
])
def test_scannet_errors(tmp_path, problem, error, message):
    scene_dir, _ = make_scene(tmp_path)
    if problem == "missing_dir":
        scene_dir = tmp_path / "scene9999_00"
    elif problem == "missing_intrinsic":
        (scene_dir / "intrinsic/intrinsic_color.txt").unlink()
    elif problem == "malformed_intrinsic":
        (scene_dir / "intrinsic/intrinsic_color.txt").write_text("55 0 31.7\n0 56 23.9\n0 0 1\n")
    elif problem == "depth_8bit":
        cv2.imwrite(str(scene_dir / "depth/2.png"), np.ones((24, 32), np.uint8))
    elif problem == "color_missing":
        (scene_dir / "color/2.jpg").unlink()
    elif problem == "malformed_pose":
        (scene_dir / "pose/10.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n")
    elif problem == "not_rigid_pose":
        (scene_dir / "pose/10.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(error, match=message):
        scene = ScanNetScene(scene_dir)
        for i in scene.frame_ids():
            scene.view(i).world_xyz()


def test_list_scenes_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        list_scenes(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no ScanNet scenes"):
        list_scenes(tmp_path)


def test_precompute_poses_in_workers(dataset_dir, tmp_path):
    root, truth = dataset_dir
    ds = InLocDataset(root, cache_dir=tmp_path)
    ds.precompute_poses(num_workers=2)
    serial = InLocDataset(root)
    for name in ds.database_names():
        camera, T, rmse = ds.cutout_pose(name)
        assert camera == serial.cutout_pose(name)[0] and np.allclose(T, serial.cutout_pose(name)[1])
