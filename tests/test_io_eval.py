"""hloc file formats, evaluation and the PnP core, on small hand-made data."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from hloc_rendernet import evaluate, io
from hloc_rendernet.geometry import (camera_center, look_at_rotation, make_camera, pose_error, pose_matrix,
                                     project)
from hloc_rendernet.localize import confs, estimate_pose, interpolate_xyz


def test_names_to_pair():
    assert io.names_to_pair("query/iphone7/IMG_1.JPG", "database/cutouts/DUC1/024/a.jpg") == \
        "query-iphone7-IMG_1.JPG/database-cutouts-DUC1-024-a.jpg"
    assert io.names_to_pair_old("a/b", "c") == "a-b_c"


def test_write_group_atomic(tmp_path):
    path = tmp_path / "f.h5"
    with h5py.File(path, "a") as fd:
        io.write_group(fd, "db/a.jpg", {"keypoints": np.zeros((3, 2), np.float16)})

        class Boom:
            def __array__(self, *a, **k):
                raise RuntimeError("interrupted")
        with pytest.raises(RuntimeError):
            io.write_group(fd, "db/b.jpg", {"keypoints": np.zeros((3, 2)), "descriptors": Boom()})
    assert io.list_h5_names(path) == ["db/a.jpg"]
    with h5py.File(path, "r") as fd:
        assert io.PARTIAL_GROUP not in fd


def test_corrupt_h5_names_the_file(tmp_path):
    path = tmp_path / "features.h5"
    path.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(io.FormatError, match="features.h5"):
        io.read_keypoints(path, "x")
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        io.read_keypoints(tmp_path / "missing.h5", "x")


def test_missing_name_in_h5(tmp_path):
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as fd:
        io.write_group(fd, "a.jpg", {"keypoints": np.zeros((2, 2))})
    with pytest.raises(KeyError, match="b.jpg.*features.h5"):
        io.read_keypoints(path, "b.jpg")


def test_poses_roundtrip_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    poses = {f"q{i}.JPG": pose_matrix(look_at_rotation(*rng.uniform(-90, 90, 2)), rng.normal(size=3))
             for i in range(5)}
    io.write_poses(tmp_path / "r.txt", poses)
    back = io.read_poses(tmp_path / "r.txt")
    for k in poses:
        np.testing.assert_allclose(back[k], poses[k], atol=1e-8)
    (tmp_path / "bad.txt").write_text("q0.JPG 1 0 0\n")
    with pytest.raises(io.FormatError, match=r"bad.txt:1"):
        io.read_poses(tmp_path / "bad.txt")
    (tmp_path / "pairs.txt").write_text("a b c\n")
    with pytest.raises(io.FormatError, match=r"pairs.txt:1"):
        io.parse_pairs(tmp_path / "pairs.txt")


def test_intrinsics_roundtrip(tmp_path):
    cams = {"query/iphone7/DUC1_IMG_0001.JPG": make_camera(4032, 3024, 3136.0)}
    io.write_intrinsics(tmp_path / "q.txt", cams)
    assert io.read_intrinsics(tmp_path / "q.txt") == cams


def test_evaluate_counts_missing_as_failures(tmp_path):
    R = look_at_rotation(10, 0)
    gt = {"DUC1_IMG_0001.JPG": pose_matrix(R, [0, 0, 0]), "DUC1_IMG_0002.JPG": pose_matrix(R, [1, 0, 0]),
          "DUC2_IMG_0001.JPG": pose_matrix(R, [0, 1, 0]), "DUC2_IMG_0002.JPG": pose_matrix(R, [0, 2, 0])}
    est = {"DUC1_IMG_0001.JPG": pose_matrix(R, [0.1, 0, 0]),  # 10 cm
           "DUC1_IMG_0002.JPG": pose_matrix(R, [1.4, 0, 0]),  # 40 cm
           "DUC2_IMG_0001.JPG": pose_matrix(R, [3, 1, 0])}  # 3 m; DUC2_IMG_0002 missing
    res = evaluate.evaluate(est, gt, thresholds="paper")  # (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°)
    assert res["DUC1"]["recall"] == [50.0, 100.0, 100.0]
    assert res["DUC2"]["recall"] == [0.0, 0.0, 50.0]
    assert res["all"]["recall"] == [25.0, 50.0, 75.0]
    assert res["DUC2"]["failures"] == 1
    out = evaluate.write_json(tmp_path / "eval.json", "Baseline", res, thresholds="paper")
    data = json.loads(out.read_text())
    assert data["Baseline"]["DUC1"] == [50.0, 100.0, 100.0] and data["Baseline"]["all"] == [25.0, 50.0, 75.0]
    assert data["thresholds"] == {"name": "paper", "values": [[0.25, 2.0], [0.5, 5.0], [5.0, 10.0]]}
    evaluate.write_json(out, "VA", res, thresholds="paper")
    assert set(json.loads(out.read_text())) == {"thresholds", "Baseline", "VA"}
    table = evaluate.markdown_table({"Baseline": res}, thresholds="paper")
    assert "| Baseline | 50.0 / 100.0 / 100.0 | 0.0 / 0.0 / 50.0 | 25.0 / 50.0 / 75.0 |" in table
    assert "(the paper's (Aachen's) thresholds)" in table and "DUC1 (0.25 m, 2° / 0.5 m, 5° / 5 m, 10°)" in table
    # InLoc's (0.25 m, 10°) / (0.5 m, 10°) / (1 m, 10°), the default: the 3 m pose is beyond them all
    res = evaluate.evaluate(est, gt)
    assert res["DUC2"]["recall"] == [0.0, 0.0, 0.0] and res["all"]["recall"] == [25.0, 50.0, 50.0]
    assert "DUC1 (0.25 m, 10° / 0.5 m, 10° / 1 m, 10°)" in evaluate.markdown_table({"Baseline": res})


def test_interpolate_xyz_bilinear_then_nearest():
    xyz = np.arange(4 * 5 * 3, dtype=np.float64).reshape(4, 5, 3)
    xyz[0, 0] = np.nan
    pts, valid = interpolate_xyz(xyz, np.array([[1.5, 2.5], [0.2, 0.1], [3.0, 3.0]]))
    np.testing.assert_allclose(pts[0], xyz[2:4, 1:3].reshape(-1, 3).mean(0))
    assert not valid[1]  # nearest is the NaN pixel itself
    pts, valid = interpolate_xyz(xyz, np.array([[0.4, 0.6]]))  # bilinear hits NaN, nearest is (0, 1)
    assert valid[0]
    np.testing.assert_allclose(pts[0], xyz[1, 0])


def test_estimate_pose_recovers_truth():
    rng = np.random.default_rng(1)
    camera = make_camera(4032, 3024, 3136.0)
    T = pose_matrix(look_at_rotation(37, 5), [0.3, -0.2, 1.0])
    center = camera_center(T)
    forward = T[2, :3]
    pts = center + forward * rng.uniform(2, 8, (300, 1)) + rng.normal(0, 1.5, (300, 3))
    uv, depth = project(pts, camera, T)
    keep = (depth > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 4031) & (uv[:, 1] > 0) & (uv[:, 1] < 3023)
    uv, pts = uv[keep], pts[keep]
    uv[:20] += rng.uniform(-500, 500, (20, 2))  # outliers
    T_est, inliers = estimate_pose(uv, pts, camera, confs["inloc"])
    dt, dr = pose_error(T_est, T)
    assert dt < 1e-3 and dr < 1e-2 and inliers[20:].all()
    assert estimate_pose(uv[:3], pts[:3], camera, confs["inloc"]) is None


@pytest.mark.slow
def test_per_view_hypotheses_find_a_pose_the_pooled_ransac_misses():
    """One view's 60 correct matches among 30 views of wrong ones (0.4% inliers in the pool): the pooled RANSAC's
    10,000 samples miss them; a RANSAC in that view finds the pose, which the pooled correspondences then
    confirm. Without groups, "per_view" is the pooled RANSAC; an unknown mode is a clear error."""
    rng = np.random.default_rng(3)
    camera = make_camera(4032, 3024, 3136.0)
    T = pose_matrix(look_at_rotation(20, 3), [0.5, 0.1, -0.4])
    center, forward = camera_center(T), T[2, :3]
    pts = center + forward * rng.uniform(2, 8, (400, 1)) + rng.normal(0, 1.5, (400, 3))
    uv, depth = project(pts, camera, T)
    keep = (depth > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 4031) & (uv[:, 1] > 0) & (uv[:, 1] < 3023)
    good_uv, good_pts = uv[keep][:200], pts[keep][:200]
    good_uv[60:] += rng.uniform(-500, 500, (140, 2))  # the view's own mismatches: 30% inliers in it
    wrong_uv = rng.uniform([0, 0], [4031, 3023], (30 * 500, 2))  # 30 views of random 2D-3D pairs
    wrong_pts = center + rng.normal(0, 6, (30 * 500, 3))
    uv2d, p3d = np.concatenate([good_uv, wrong_uv]), np.concatenate([good_pts, wrong_pts])
    groups = np.concatenate([np.zeros(200, int), 1 + np.arange(30 * 500) // 500])
    conf = {**confs["inloc"], "hypotheses": "per_view"}
    pooled = estimate_pose(uv2d, p3d, camera, confs["inloc"], groups=groups)
    assert pooled is None or pose_error(pooled[0], T)[0] > 1.0  # the case this mode is for
    T_est, inliers = estimate_pose(uv2d, p3d, camera, conf, groups=groups)
    dt, dr = pose_error(T_est, T)
    assert dt < 0.01 and dr < 0.1 and inliers[:60].all() and inliers.sum() < 90
    # without groups, "per_view" is the pooled RANSAC (on the good view and two wrong ones: the same branch as on
    # all 31, at a tenth of the RANSAC's cost)
    some = slice(0, 1200)
    without, pooled_some = (estimate_pose(uv2d[some], p3d[some], camera, c) for c in (conf, confs["inloc"]))
    assert (without is None) == (pooled_some is None)
    if pooled_some is not None:
        np.testing.assert_array_equal(without[0], pooled_some[0])
        np.testing.assert_array_equal(without[1], pooled_some[1])
    with pytest.raises(ValueError, match="hypotheses"):
        estimate_pose(uv2d, p3d, camera, {**conf, "hypotheses": "per_cluster"}, groups=groups)


# A process holding an HDF5 file open (h5py alone: it starts in a fraction of the time a spawned copy of this module,
# with torch, takes on a loaded machine); it says "open", then holds the file until its stdin closes.
HOLD_OPEN = "import sys, h5py\nwith h5py.File(sys.argv[1], 'r', libver='latest'):\n    print('open', flush=True)\n" \
            "    sys.stdin.read()\n"


def test_open_h5_names_a_file_another_process_holds(tmp_path):
    """HDF5's file lock is not corruption: the error says another process has the file open."""
    path = tmp_path / "feats.h5"
    with h5py.File(path, "w") as f:
        f["x"] = 1
    holder = subprocess.Popen([sys.executable, "-c", HOLD_OPEN, str(path)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"  # waits for the holder (an empty line: it failed)
        with pytest.raises(OSError, match="feats.h5 is open in another process") as err:
            io.open_h5(path, "a", what="features file")
        assert not isinstance(err.value, io.FormatError)
    finally:
        holder.stdin.close()
        holder.wait(60)
    with io.open_h5(path, "a") as f:  # released: opens, nothing was harmed
        assert f["x"][()] == 1
