"""The database points file (db_points) and the batched inlier test of the per-view PnP, on the tiny preset."""

import json
import logging
import shutil
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hloc_rendernet import db_points, filenames, geometry, io, localize, match_features, provenance
from hloc_rendernet.io import FormatError

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class CountingDataset:
    """env's dataset, counting the per-pixel 3D reads per name."""

    def __init__(self, dataset):
        self.dataset, self.reads = dataset, Counter()
        self.root = dataset.root

    def world_xyz(self, name):
        self.reads[name] += 1
        return self.dataset.world_xyz(name)

    def __getattr__(self, key):
        return getattr(self.dataset, key)


@pytest.fixture
def feats(env, tmp_path):
    """A copy of env's features (its points file goes beside it, not into the shared fixture's folder)."""
    dst = tmp_path / "feats.h5"
    shutil.copy(env["clean"] / "feats.h5", dst)
    return dst


def _set_keypoints(path, name, keypoints):
    with h5py.File(path, "a") as fd:
        del fd[name]["keypoints"]
        fd[name].create_dataset("keypoints", data=keypoints)


def test_points_equal_interpolate_xyz_of_every_keypoint_nan_where_invalid(env, feats):
    names = env["db"][:3]
    # keypoints off the image (clipped), on its border and inside; the stored rows must be interpolate_xyz's
    edge = np.array([[-3.0, -2.0], [0.0, 0.0], [1e4, 1e4], [0.49, 7.51]])
    with h5py.File(feats, "a") as fd:
        kp = fd[names[0]]["keypoints"][()]
    _set_keypoints(feats, names[0], np.concatenate([kp, edge.astype(kp.dtype)]))
    path = db_points.main(feats, env["dataset"].world_xyz, names, dataset_root=env["ds"])
    assert path == feats.with_name("points3d-feats.h5")
    nan_rows = 0
    with h5py.File(path, "r") as fp, h5py.File(feats, "r") as ff:
        assert fp.attrs["features"] == str(feats)
        for name in names:
            kp = ff[name]["keypoints"][()]
            stored = fp[name]["points3d"][()]
            assert stored.dtype == np.float64 and stored.shape == (len(kp), 3)
            xyz = env["dataset"].world_xyz(name)
            for i in range(0, len(kp), max(1, len(kp) // 50)):  # one keypoint at a time, as the pairs read them
                p, valid = localize.interpolate_xyz(xyz, kp[i:i + 1].astype(np.float64))
                if valid[0]:
                    np.testing.assert_array_equal(stored[i], p[0])
                else:
                    assert np.isnan(stored[i]).all()
            p, valid = localize.interpolate_xyz(xyz, kp)
            np.testing.assert_array_equal(stored[valid], p[valid])
            assert np.isnan(stored[~valid]).all()
            nan_rows += int((~valid).sum())
    assert nan_rows > 0, "the tiny cutouts should have keypoints without 3D (sky, holes)"


def test_stale_points_are_refused_by_the_reader_and_rebuilt_by_main(env, feats, caplog):
    name = env["db"][1]
    path = db_points.main(feats, env["dataset"].world_xyz, [name])
    with h5py.File(feats, "r") as ff:
        kp = ff[name]["keypoints"][()]
    moved = kp.copy()
    moved[0] += 1.0
    _set_keypoints(feats, name, moved)
    reader = db_points.DatabasePoints(path)
    with pytest.raises(FormatError, match=f"(?s){name}.*{path}.*other keypoints.*{feats}"):
        reader.points(name, moved.astype(np.float64), np.arange(3), str(feats))
    reader.close()
    log = logging.getLogger("hloc_rendernet")  # propagate is off: hand caplog's handler to it
    log.addHandler(caplog.handler)
    try:
        db_points.main(feats, env["dataset"].world_xyz, [name])
    finally:
        log.removeHandler(caplog.handler)
    assert "rebuilding" in caplog.text and str(feats) in caplog.text and str(path) in caplog.text
    reader = db_points.DatabasePoints(path)
    pts, valid = reader.points(name, moved.astype(np.float64), np.arange(len(moved)), str(feats))
    ref, ref_valid = localize.interpolate_xyz(env["dataset"].world_xyz(name), moved)
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_array_equal(pts[valid], ref[valid])
    with pytest.raises(KeyError, match="not in database points file"):
        reader.points(env["db"][2], kp.astype(np.float64), np.arange(2))
    reader.close()


@pytest.mark.parametrize("hypotheses", ["pooled", "per_view"])
def test_localization_is_identical_with_and_without_the_points_file(env, feats, tmp_path, hypotheses):
    """Each view's 3D read once (not once per pair), the same logs and poses as sampling the maps per pair."""
    query, db = env["query"], env["db"]
    pairs = tmp_path / "pairs.txt"
    io.write_pairs(pairs, [(query, r) for r in db])
    matches = match_features.main(match_features.confs["NN-mutual"], pairs, feats, matches=tmp_path / "m.h5")
    conf = {**localize.confs["inloc"], "hypotheses": hypotheses, "skip_matches": 0}
    camera = env["dataset"].query_camera(query)
    with h5py.File(feats, "r") as ff, h5py.File(matches, "r") as fm:
        per_pair = localize.localize_query(query, camera, db, localize.Database3D(env["dataset"].world_xyz), ff, fm,
                                           conf)
    counting = CountingDataset(env["dataset"])
    results = localize.main(None, pairs, feats, matches, tmp_path / "results.txt", conf=conf, dataset=counting)
    assert counting.reads == Counter(db)  # every retrieved view once, while building the points file
    with h5py.File(feats, "r") as ff, h5py.File(matches, "r") as fm:
        db3d = localize.Database3D(None, points3d=filenames.points3d(feats))  # no per-pixel 3D to fall back to
        stored = localize.localize_query(query, camera, db, db3d, ff, fm, conf)
        db3d.close()
    assert per_pair["success"] and per_pair["num_inliers"] >= conf["min_inliers"]
    for log in (per_pair, stored):
        log.pop("time_s")
    np.testing.assert_array_equal(per_pair.pop("cam_from_world"), stored.pop("cam_from_world"))
    assert per_pair == stored
    poses = io.read_poses(results)
    assert list(poses) == [query.split("/")[-1]]
    localize.main(None, pairs, feats, matches, tmp_path / "again.txt", conf=conf, dataset=counting)
    assert counting.reads == Counter(db)  # the second run reads no map
    assert (tmp_path / "again.txt").read_bytes() == results.read_bytes()


def test_a_finished_results_file_is_reused_and_another_conf_refused(env, feats, tmp_path, caplog):
    """localize reuses results and logs of the same record (a rerun listing finished rows costs nothing), refuses
    another conf's without overwrite and recomputes with it; a view RANSAC sized for a higher inlier ratio
    (per_view_min_inlier_ratio) gives the same pose where the right views' ratios are far above it."""
    query, db = env["query"], env["db"]
    pairs = tmp_path / "pairs.txt"
    io.write_pairs(pairs, [(query, r) for r in db])
    matches = match_features.main(match_features.confs["NN-mutual"], pairs, feats, matches=tmp_path / "m.h5")
    conf = {**localize.confs["inloc"], "hypotheses": "per_view", "skip_matches": 0}
    results = tmp_path / "results.txt"
    localize.main(None, pairs, feats, matches, results, conf=conf, dataset=env["dataset"])
    logs = Path(f"{results}_logs.json")
    stamps = (results.stat().st_mtime_ns, logs.stat().st_mtime_ns)
    log = logging.getLogger("hloc_rendernet")  # propagate is off: hand caplog's handler to it
    log.addHandler(caplog.handler)
    try:
        localize.main(None, pairs, feats, matches, results, conf=conf, dataset=env["dataset"])
    finally:
        log.removeHandler(caplog.handler)
    assert "Reusing" in caplog.text and (results.stat().st_mtime_ns, logs.stat().st_mtime_ns) == stamps
    capped = {**conf, "per_view_min_inlier_ratio": 0.3}
    with pytest.raises(provenance.ProvenanceError, match="per_view_min_inlier_ratio"):
        localize.main(None, pairs, feats, matches, results, conf=capped, dataset=env["dataset"])
    assert results.stat().st_mtime_ns == stamps[0]  # the refusal destroyed nothing
    localize.main(None, pairs, feats, matches, results, conf=capped, dataset=env["dataset"], overwrite=True)
    assert json.loads(logs.read_text())["conf"]["per_view_min_inlier_ratio"] == 0.3
    again = localize.main(None, pairs, feats, matches, tmp_path / "uncapped.txt", conf=conf, dataset=env["dataset"])
    np.testing.assert_allclose(np.stack(list(io.read_poses(results).values())),
                               np.stack(list(io.read_poses(again).values())), atol=1e-9)


def test_batched_reprojection_inliers_equal_the_per_pose_test():
    rng = np.random.default_rng(0)
    camera = geometry.make_camera(640, 480, 500.0)
    n = 5000
    p3d = rng.normal(size=(n, 3)) * 4 + [0, 0, 6]
    p3d[:5] = np.nan  # invalid points are never inliers
    p2d = rng.uniform(0, 640, size=(n, 2))
    Ts = np.stack([np.eye(4)] + [geometry.pose_matrix(Rotation.random(random_state=i).as_matrix(),
                                                      rng.normal(size=3) * 0.3) for i in range(12)])
    # a threshold equal to one point's own error: '<' must exclude it in both forms (bitwise the same errors)
    uv, _ = geometry.project(p3d, camera, Ts[3])
    max_error = float(np.linalg.norm(uv - p2d, axis=1)[100])
    batched = geometry.reprojection_inliers(Ts, p2d, p3d, camera, max_error)
    chunked = geometry.reprojection_inliers(Ts, p2d, p3d, camera, max_error, chunk=3 * n)
    assert batched.shape == (len(Ts), n) and batched.dtype == bool and not batched[:, :5].any()
    for k, T in enumerate(Ts):
        uv, depth = geometry.project(p3d, camera, T)  # the per-pose definition
        with np.errstate(invalid="ignore"):
            reference = (depth > 0) & (np.linalg.norm(uv - p2d, axis=1) < max_error)
        np.testing.assert_array_equal(batched[k], reference)
        np.testing.assert_array_equal(geometry.reprojection_inliers(T, p2d, p3d, camera, max_error), reference)
    np.testing.assert_array_equal(chunked, batched)
    assert not batched[3, 100] and batched.any()
