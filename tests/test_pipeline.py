"""The whole baseline chain on the `tiny` preset: files in hloc's formats, localization, errors."""

import json
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from hloc_rendernet import evaluate, extract_features, io, localize, match_features
from hloc_rendernet.datasets import synthetic
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.geometry import pose_error
from pipelines import inloc as inloc_pipeline

from conftest import TINY_SEED, TINY_SETTINGS


@pytest.fixture(scope="module")
def baseline(tiny_baseline_of):
    """The session's baseline on the tiny dataset (conftest; the default backend), read only."""
    return tiny_baseline_of()


def test_pipeline_writes_hloc_files_and_eval(baseline, tiny):
    outputs, run = baseline
    res = run.evaluation
    data = json.loads((outputs / "eval.json").read_text())
    assert set(data["Baseline"]) >= {"DUC1", "DUC2", "all"}
    assert all(len(data["Baseline"][k]) == 3 for k in ("DUC1", "DUC2", "all"))
    dataset = InLocDataset(tiny)
    features = next(outputs.glob("feats-*.h5"))
    names = io.list_h5_names(features)
    assert set(names) == set(dataset.database_names() + dataset.query_names())
    with h5py.File(features, "r") as fd:
        grp = fd[names[0]]
        assert grp["keypoints"].ndim == 2 and grp["keypoints"].shape[1] == 2
        assert grp["descriptors"].shape == (64, grp["keypoints"].shape[0])
        assert grp["scores"].shape == (grp["keypoints"].shape[0],)
        assert grp["image_size"].shape == (2,)
    logs = json.loads(next(outputs.glob("*_baseline.txt_logs.json")).read_text())
    assert set(logs["loc"]) == set(dataset.query_names())
    assert res["all"]["num_queries"] == len(dataset.query_names())
    # the files the RenderNet pipeline builds on, returned by the run
    assert {k: run.files[k] for k in ("features", "matches", "results")} == {
        "features": features, "matches": next(outputs.glob("matches-*.h5")),
        "results": next(outputs.glob("*_baseline.txt"))}
    assert all(Path(run.files[k]).is_file() for k in ("global_features", "global_model", "pairs"))
    assert run.files["query_names"] == dataset.query_names() and run.files["db_names"] == dataset.database_names()


@pytest.mark.slow
def test_query_at_a_cutout_pose_is_localized(tiny, tmp_path):
    """A database cutout used as a query comes out at its own pose (5 cm, 1 deg)."""
    src = InLocDataset(tiny)
    db_name = [n for n in src.database_names() if n.endswith("_0.jpg")][3]
    camera, T_true, _ = src.cutout_pose(db_name)
    # A dataset whose only query is that cutout (the database is shared by a symlink-free copy).
    root = tmp_path / "ds"
    shutil.copytree(tiny / "database", root / "database")
    (root / "query" / "iphone7").mkdir(parents=True)
    query = "query/iphone7/DUC1_IMG_9999.JPG"
    cv2.imwrite(str(root / query), cv2.imread(str(tiny / db_name)))
    io.write_intrinsics(root / "queries_with_intrinsics.txt", {query: camera})
    io.write_poses(root / "query_poses.txt", {query.split("/")[-1]: T_true})
    # (the baseline's database files are not copied in: they record the other dataset root, and the pipeline
    # refuses files made for another dataset)
    res = inloc_pipeline.run(root, tmp_path / "out", **{**TINY_SETTINGS, "num_retrieved": 3}).evaluation
    results = io.read_poses(next((tmp_path / "out").glob("*_baseline.txt")))
    dt, dr = pose_error(results["DUC1_IMG_9999.JPG"], T_true)
    assert dt < 0.05 and dr < 1.0, (dt, dr)
    assert res["all"]["recall"][0] == 100.0


def test_query_without_matches_is_logged_as_failed(tiny, baseline, tmp_path):
    outputs, _ = baseline
    features = next(outputs.glob("feats-*.h5"))
    dataset = InLocDataset(tiny)
    query, db = dataset.query_names()[0], dataset.database_names()[:2]
    pairs = tmp_path / "pairs.txt"
    io.write_pairs(pairs, [(query, r) for r in db])
    matches = tmp_path / "matches.h5"
    num_kp = io.read_keypoints(features, query).shape[0]
    with h5py.File(matches, "w") as fd:  # an empty match set for each pair
        for r in db:
            io.write_group(fd, io.names_to_pair(query, r), {"matches0": -np.ones(num_kp, np.int16),
                                                            "matching_scores0": np.zeros(num_kp, np.float16)})
    results = localize.main(tiny, pairs, features, matches, tmp_path / "results.txt", dataset=dataset)
    logs = json.loads((tmp_path / "results.txt_logs.json").read_text())
    assert logs["loc"][query]["success"] is False and "no usable matches" in logs["loc"][query]["reason"]
    assert io.read_poses(results) == {}
    res = evaluate.evaluate(io.read_poses(results), io.read_poses(tiny / "query_poses.txt"))
    assert res["all"]["failures"] == len(dataset.query_names())


def test_unknown_names_give_clear_errors(tiny, baseline, tmp_path):
    outputs, _ = baseline
    features = next(outputs.glob("feats-*.h5"))
    pairs = tmp_path / "pairs.txt"
    io.write_pairs(pairs, [("query/iphone7/NOPE.JPG", InLocDataset(tiny).database_names()[0])])
    with pytest.raises(KeyError, match="NOPE.JPG"):
        match_features.main(match_features.confs["NN-mutual"], pairs, features, matches=tmp_path / "m.h5")
    with pytest.raises(FileNotFoundError, match="does-not-exist"):
        extract_features.main(extract_features.confs["xfeat"], tmp_path / "does-not-exist", tmp_path)


def test_inloc_reader_on_generated_data(tiny):
    """The real-layout reader recovers each generated cutout's camera and pose from XYZcut alone."""
    dataset = InLocDataset(tiny)
    camera_true = synthetic.cutout_camera("tiny")
    for floor in ("DUC1", "DUC2"):
        scene = synthetic.build_floor("tiny", TINY_SEED, floor)
        scan_id, world_from_scan = scene.scans[0]
        for yaw, pitch in ((0, 0), (150, -30), (300, 30)):
            name = synthetic.cutout_name(floor, scan_id, yaw, pitch)
            camera, T, rmse = dataset.cutout_pose(name)
            assert rmse < 1.0
            np.testing.assert_allclose(camera["params"], camera_true["params"], atol=0.05)
            dt, dr = pose_error(T, synthetic.cutout_pose(world_from_scan, yaw, pitch))
            assert dt < 1e-3 and dr < 0.01, (name, dt, dr)
            xyz = dataset.world_xyz(name)
            _, xyz_true = synthetic.render_view(scene, camera_true, synthetic.cutout_pose(world_from_scan, yaw, pitch))
            valid = np.isfinite(xyz_true).all(-1)
            assert (np.isfinite(xyz).all(-1) == valid).all()
            assert np.abs(xyz[valid] - xyz_true[valid]).max() < 1e-3
