"""View augmentation and pose refinement on the `tiny` preset: virtual 3D points, PR, failures, the ablation rows."""

import json

import h5py
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hloc_rendernet import build_virtual_db as B
from hloc_rendernet import io, localize, match_features, pairs_from_overlaps, pairs_from_retrieval
from hloc_rendernet.datasets.synthetic import cameras
from hloc_rendernet.geometry import pixel_rays, pose_error
from hloc_rendernet.pose_refinement import PoseRefiner
from hloc_rendernet.render_image_net import RenderImageNet
from hloc_rendernet.rendernet import RenderNet, save_checkpoint
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from bench import bench_va
from pipelines import rendernet as pipeline
from conftest import TINY_SETTINGS, TruePoses, copy_outputs
from test_build_virtual_db import TEACHERS, _copy_files

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _perturbed(T: np.ndarray, metres: float, degrees: float, seed: int = 0) -> np.ndarray:
    """T with its centre moved by `metres` and its rotation turned by `degrees` (random directions)."""
    rng = np.random.default_rng(seed)
    d, axis = rng.normal(size=3), rng.normal(size=3)
    R = Rotation.from_rotvec(np.deg2rad(degrees) * axis / np.linalg.norm(axis)).as_matrix() @ T[:3, :3]
    center = -T[:3, :3].T @ T[:3, 3] + metres * d / np.linalg.norm(d)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, -R @ center
    return out


@pytest.fixture(scope="module")
def va(env):
    """A virtual view at the exact pose of a database cutout, built into a copy of the features."""
    cutout = env["db"][2]
    camera, T, _ = env["dataset"].cutout_pose(cutout)
    dst = env["root"] / "va"
    feats, glob = _copy_files(env, dst)
    view = {"name": "virtual/DUC1/000/DUC_virtual_000_at_cutout.jpg", "camera": camera, "cam_from_world": T,
            "floor": "DUC1", "scan": "000"}
    geo = B.main(None, feats, glob, env["ckpt"], dst / "out", dataset=env["dataset"], views=[view],
                 conf={"validate": False})
    return {"cutout": cutout, "camera": camera, "T": T, "feats": feats, "glob": glob, "geo": geo,
            "virtual": view["name"], "dir": dst}


def test_a_query_matched_only_to_a_virtual_view_is_localized_through_its_3d_points(env, va, tmp_path):
    """The cutout's own image as the query, its one retrieved view a virtual view: the pose comes from the
    virtual view's stored 3D points (the real per-pixel 3D is never read) and is the cutout's."""
    query, far = va["cutout"], env["db"][-1]  # far: a real view of another scan, few (wrong) matches
    pairs = tmp_path / "pairs.txt"
    io.write_pairs(pairs, [(query, va["virtual"]), (query, far)])
    matches = match_features.main(match_features.confs["NN-mutual"], pairs, va["feats"], matches=tmp_path / "m.h5")
    read = []

    def world_xyz(name):
        read.append(name)
        return env["dataset"].world_xyz(name)

    db3d = localize.Database3D(world_xyz, va["geo"])
    with h5py.File(va["feats"], "r") as ff, h5py.File(matches, "r") as fm:
        log = localize.localize_query(query, va["camera"], [va["virtual"], far], db3d, ff, fm,
                                      {**localize.confs["inloc"], "skip_matches": 0})
    db3d.close()
    assert log["success"]
    dt, dr = pose_error(log["cam_from_world"], va["T"])
    assert dt < 0.05 and dr < 1.0, (dt, dr)
    virtual, real = log["retrieved"]
    assert virtual["inliers"] > 0.9 * log["num_inliers"] and log["num_virtual_inliers"] == virtual["inliers"]
    assert va["virtual"] not in read  # the virtual view's 3D comes from virtual-geometry.h5


def test_missing_virtual_geometry_is_a_clear_error(env, va, tmp_path):
    db3d = localize.Database3D(env["dataset"].world_xyz)
    with pytest.raises(KeyError, match="no virtual geometry file"):
        db3d.points(va["virtual"], np.zeros((3, 2)), np.arange(3))
    with pytest.raises(FileNotFoundError, match="virtual geometry file"):
        localize.Database3D(env["dataset"].world_xyz, tmp_path / "nope.h5")


def test_whitened_retrieval_ranks_real_and_virtual_views_together(env, va, tmp_path):
    pairs = tmp_path / "pairs.txt"
    query, db = env["db"][5], env["db"] + [va["virtual"]]
    pairs_from_retrieval.main(va["glob"], pairs, len(db), query_list=[query], db_list=db, whiten=True)
    retrieved = [r for _, r in io.parse_pairs(pairs)]
    # whitened cosines are centred: no min_score cut, every other database view (real or virtual) is ranked
    assert sorted(retrieved) == sorted(set(db) - {query})
    with pytest.raises(ValueError, match="at least 2"):
        pairs_from_retrieval.main(va["glob"], tmp_path / "one.txt", 1, query_list=[query], db_list=[va["virtual"]],
                                  whiten=True)


def test_pose_refinement_brings_a_perturbed_pose_back(env, va):
    """30 cm and 3 degrees off; one round of PR (untrained RenderNet_L, whose descriptors are the projected ones;
    the default rule, with no pooled correspondences: the rendered view's matches judge) comes back within 5 cm
    and 1 degree."""
    refiner = PoseRefiner(env["dataset"], va["feats"], env["ckpt"], {"rounds": 1})
    query = io.read_features(va["feats"], va["cutout"])
    start = _perturbed(va["T"], 0.30, 3.0)
    assert pose_error(start, va["T"])[0] == pytest.approx(0.30)
    no_pooled = {"points2d": np.zeros((0, 2)), "points3d": np.zeros((0, 3)), "max_error": 4.0}
    T, inliers, logs = refiner.refine(query, va["camera"], start, 0, "DUC1", localize.estimate_pose,
                                      localize.confs["inloc"], no_pooled)
    dt, dr = pose_error(T, va["T"])
    assert dt < 0.05 and dr < 1.0, (dt, dr, logs)
    assert logs[0]["kept"] and logs[0]["num_inliers"] == inliers > 20
    # the inlier_ratio rule: a refined pose with far fewer inliers than the coarse one (under min_inlier_ratio)
    # is not kept
    refiner.conf = {**refiner.conf, "accept": "inlier_ratio"}
    T2, inl2, logs2 = refiner.refine(query, va["camera"], start, 10**6, "DUC1", localize.estimate_pose,
                                     localize.confs["inloc"])
    assert not logs2[0]["kept"] and np.array_equal(T2, start) and inl2 == 10**6


def test_pose_refinement_refuses_another_teachers_checkpoint(env, va, tmp_path):
    """A checkpoint trained with another local teacher than the features file's: a clear error naming both, and
    the projected mode (no checkpoint) is not checked."""
    torch.manual_seed(0)
    net = RenderNet({"descriptor_dim": 64, "global_dim": 8})
    other = save_checkpoint(tmp_path / "superpoint-net.pt", net, {"model": net.conf},
                            {"local": "superpoint", "global": "gem"})
    with pytest.raises(ValueError, match=r"Teacher mismatch.*superpoint-net.pt.*'superpoint'.*xfeat"):
        PoseRefiner(env["dataset"], va["feats"], other)
    PoseRefiner(env["dataset"], va["feats"], None, {"describe": "projected"})


def _pooled_at(T: np.ndarray, camera: dict, n: int, seed: int = 0) -> dict:
    """n exact 2D-3D correspondences of a camera at T (points 2 - 6 m in front of it), as localize pools them."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([0, 0], [camera["width"] - 1, camera["height"] - 1], (n, 2))
    points_cam = pixel_rays(camera, uv) * rng.uniform(2, 6, (n, 1))
    points_world = (points_cam - T[:3, 3]) @ T[:3, :3]
    return {"points2d": uv, "points3d": points_world,
            "max_error": localize.ransac_max_error(camera, localize.confs["inloc"])}


def test_shared_inliers_rule_keeps_the_pose_the_pooled_and_rendered_matches_support(env, va):
    """accept 'shared_inliers' scores both poses on the same correspondences (the coarse PnP's plus the rendered
    view's): pooled matches that agree with the truth keep the refined pose; many pooled matches that agree with
    the perturbed pose (a wrong coarse pose that many retrieved views support) keep that one."""
    refiner = PoseRefiner(env["dataset"], va["feats"], env["ckpt"], {"accept": "shared_inliers"})
    query = io.read_features(va["feats"], va["cutout"])
    start = _perturbed(va["T"], 0.30, 3.0)
    args = (query, va["camera"], start, 10**6, "DUC1", localize.estimate_pose, localize.confs["inloc"])
    T, _, logs = refiner.refine(*args, pooled=_pooled_at(va["T"], va["camera"], 200))
    assert logs[0]["kept"] and logs[0]["shared_inliers"] > logs[0]["previous_shared_inliers"]
    assert pose_error(T, va["T"])[0] < 0.05  # kept although the refined PnP has far fewer than 10**6 inliers
    T2, _, logs2 = refiner.refine(*args, pooled=_pooled_at(start, va["camera"], 5000))
    assert not logs2[0]["kept"] and np.array_equal(T2, start)
    assert logs2[0]["previous_shared_inliers"] >= 5000 > logs2[0]["shared_inliers"]
    with pytest.raises(ValueError, match="shared_inliers.*correspondences"):
        refiner.refine(*args)


def test_query_without_matches_in_either_stage_is_logged_as_failed(env, va, tmp_path):
    query = va["cutout"]
    pairs = tmp_path / "pairs.txt"
    io.write_pairs(pairs, [(query, va["virtual"]), (query, env["db"][0])])
    num_kp = io.read_keypoints(va["feats"], query).shape[0]
    matches = tmp_path / "matches.h5"
    with h5py.File(matches, "w") as fd:
        for r in (va["virtual"], env["db"][0]):
            io.write_group(fd, io.names_to_pair(query, r), {"matches0": -np.ones(num_kp, np.int16),
                                                            "matching_scores0": np.zeros(num_kp, np.float16)})

    class Cameras:  # the cutout as a query: its camera
        def query_camera(self, name):
            return va["camera"]

        def __getattr__(self, name):
            return getattr(env["dataset"], name)

    refiner = PoseRefiner(env["dataset"], va["feats"], env["ckpt"])
    results = localize.main(None, pairs, va["feats"], matches, tmp_path / "results.txt", dataset=Cameras(),
                            virtual_geometry=va["geo"], refiner=refiner)
    logs = json.loads((tmp_path / "results.txt_logs.json").read_text())
    assert logs["loc"][query]["success"] is False and "no usable matches" in logs["loc"][query]["reason"]
    assert "refinement" not in logs["loc"][query] and io.read_poses(results) == {}


@pytest.mark.slow
def test_ablation_writes_every_row(tiny, tiny_baseline_of, tmp_path, monkeypatch):
    """All rows of the paper's Table II, by name, in the table and eval.json (untrained networks, few views)."""
    # the session's baseline folder (its features, global descriptors and fitted model; the Baseline row is
    # localized again with num_retrieved 3), and the generator's exact cutout poses (pose recovery: test_pipeline)
    out = copy_outputs(tiny_baseline_of()[0], tmp_path / "out")
    monkeypatch.setattr(pipeline, "InLocDataset", TruePoses)
    kw = {"num_retrieved": 3, "resize_max": TINY_SETTINGS["resize_max"]}
    gmodel = GlobalModel.load(next(out.glob("global-feats-*-model.npz")))
    torch.manual_seed(0)
    net = RenderNet({"descriptor_dim": 64, "global_dim": gmodel.dim})
    ri = RenderImageNet({})
    ckpts = {"finetune": save_checkpoint(tmp_path / "rn.pt", net, {"model": net.conf}, TEACHERS),
             "pretrain": save_checkpoint(tmp_path / "rn0.pt", net, {"model": net.conf}, TEACHERS),
             "render_image": save_checkpoint(tmp_path / "ri.pt", ri, {"model": ri.conf}, TEACHERS)}
    few = {"directions": ["front"], "yaws": [0, 120, 240], "floors": {}}
    res = pipeline.run(tiny, out, rows=tuple(pipeline.ROWS), checkpoints=ckpts, virtual_conf=few, **kw)
    assert list(res) == list(pipeline.ROWS)
    data = json.loads((out / "eval.json").read_text())
    assert data.pop("thresholds")["name"] == "inloc"  # InLoc's metric by default
    assert set(data) == set(pipeline.ROWS) >= {
        "Baseline", "VA (RenderImageNet)", "VA (RenderNet)", "VA + PR (full RenderNet)",
        "VA (RenderNet w/o local)", "VA (RenderNet w/o finetune)"} == set(pipeline.PAPER_ROWS)
    for row in data.values():
        assert all(len(row[k]) == 3 for k in ("DUC1", "DUC2", "all"))
    table = (out / "ablation.md").read_text()
    assert all(f"| {r} |" in table for r in pipeline.ROWS)
    # the oracle row retrieved the 3 cutouts that see most of each query, with the stock Baseline's pooled PnP
    overlaps = pairs_from_overlaps.read_overlaps(tiny / "query_overlaps.txt")
    oracle = io.parse_retrieval(out / "pairs-query-oracle3.txt")
    assert oracle and all(oracle[q] == [n for n, _ in overlaps[q][:3]] for q in oracle)
    (logs,) = out.glob(f"*_{pipeline.row_slug('Baseline (oracle retrieval)')}.txt_logs.json")
    assert json.loads(logs.read_text())["conf"]["hypotheses"] == "pooled"
    # augmented retrieval: each query's Baseline pairs first, in order, then only virtual views of the joint top 3
    vdir = pipeline.row_dir(out, "VA (RenderNet)")
    real = io.parse_retrieval(out / "pairs-query-vlad3.txt")
    joint = io.parse_retrieval(vdir / "pairs-query-va-vlad3.txt")
    augmented = io.parse_retrieval(vdir / "pairs-query-va-augment-vlad3.txt")
    assert set(augmented) == set(real)
    for q, views in augmented.items():
        assert views[:len(real[q])] == real[q]
        assert views[len(real[q]):] == [r for r in joint[q] if r.startswith("virtual/")]
    # bench_va reads the same folder: recall of each retrieval, virtual inliers, VA minus the per-view control
    report = bench_va.main(out, tiny)
    assert report["real_view_agreement"] >= 0.9  # its ray-cast overlaps against the generator's on real views
    joint_recall = next(v for k, v in report["recall"].items() if "VA (RenderNet)" in k.split(" / "))
    real_recall = next(v for k, v in report["recall"].items() if "Baseline" in k.split(" / "))
    assert all(real_recall[g]["virtual_share"] == [0.0] * 5 for g in real_recall)
    first_virtual = [views[0].startswith("virtual/") for views in joint.values()]
    assert joint_recall["all"]["virtual_share"][0] == pytest.approx(100.0 * np.mean(first_virtual))
    # a virtual view's overlap (rays to the query's points) against the generator's rule (its rendered depth)
    overlaps = bench_va.Overlaps(tiny, [vdir / "virtual-geometry.h5"])
    for v in io.list_h5_names(vdir / "virtual-geometry.h5")[:3]:
        floor, camera, T = overlaps.view(v)
        depth = cameras._render(overlaps.scene(floor), camera, T)["depth"]
        for q in [q for q in sorted(joint) if f"/{floor}_" in q]:
            points, n_total = overlaps.query(q)
            rule = cameras._overlaps(points, np.zeros(len(points), np.int64), np.array([n_total], float), camera, T,
                                     depth, overlaps.knobs["overlap_depth_tol"])[0]
            assert overlaps(q, v) == pytest.approx(rule, abs=0.05)
    va_logs = json.loads(bench_va.row_logs(out, "VA (RenderNet)").read_text())["loc"]
    ok = [v for v in va_logs.values() if v["success"]]
    share = 100.0 * sum(v["num_virtual_inliers"] for v in ok) / sum(v["num_inliers"] for v in ok)
    assert report["inliers"]["VA (RenderNet)"]["all"]["virtual_inliers"] == pytest.approx(share)
    assert "VA (RenderNet)" in report["minus_control"] and "Baseline" not in report["inliers"]
    # the virtual views of each mode went into their own copies of the features; the baseline's are untouched
    assert not any(n.startswith("virtual/") for n in io.list_h5_names(next(out.glob("feats-*.h5"))))
