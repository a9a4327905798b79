"""Virtual viewpoints on the generator's tiny preset: sampling, validity, poses files."""

import re

import numpy as np
import pytest

from hloc_rendernet import virtual_views as V
from hloc_rendernet.datasets import synthetic as S
from hloc_rendernet.datasets.inloc import parse_cutout_name
from hloc_rendernet.geometry import camera_center
from hloc_rendernet.io import FormatError

from conftest import TINY_SEED, TruePoses


@pytest.fixture(scope="module")
def dataset(tiny):
    return TruePoses(tiny)


@pytest.fixture(scope="module")
def views(dataset):
    return V.sample_poses(dataset)


def test_sample_poses(dataset, views):
    conf = V.load_conf()
    scans = dataset.scans()
    assert len(views) == len(scans) * 4 * 12
    frames = {(f["floor"], f["scan"]): f for f in V.scan_frames(dataset)}
    pattern = re.compile(r"^virtual/(DUC[12])/(\d{3})/DUC_virtual_\2_(front|back|left|right)_(\d+)\.jpg$")
    offsets = {"front": 0, "left": 90, "back": 180, "right": 270}
    assert len({v["name"] for v in views}) == len(views)
    for v in views:
        m = pattern.match(v["name"])
        assert m, v["name"]
        floor, scan, direction, yaw = m[1], m[2], m[3], int(m[4])
        assert (v["floor"], v["scan"], v["direction"], v["yaw"]) == (floor, scan, direction, yaw)
        assert yaw % 30 == 0 and 0 <= yaw < 360
        frame = frames[(floor, scan)]
        T = v["cam_from_world"]
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
        # centre: horizontal move by d along the direction, relative to the scan's yaw 0
        d = conf["floors"][floor]["distance"]
        move = camera_center(T) - frame["center"]
        assert abs(move[2]) < 1e-9 and np.isclose(np.linalg.norm(move), d)
        move_yaw = np.degrees(np.arctan2(move[1], move[0])) - frame["yaw0"] - offsets[direction]
        assert np.isclose((move_yaw + 180) % 360 - 180, 0, atol=1e-6)
        # level camera, yaw on the 30-degree grid of the scan's yaw 0
        assert abs(T[2, 2]) < 1e-9 and np.isclose(T[1, 2], -1)  # optical axis horizontal, image down = -z
        rel = V.horizontal_yaw(T) - frame["yaw0"] - yaw
        assert np.isclose((rel + 180) % 360 - 180, 0, atol=1e-6)
        assert v["camera"] == S.cutout_camera("tiny")
    # yaw 0 of a scan is its yaw-0 cutout's direction (the scan frame's x axis here)
    for (floor, scan), f in frames.items():
        R = dataset.scan_alignment(f["cutouts"][0])[:3, :3]
        assert np.isclose(f["yaw0"], np.degrees(np.arctan2(R[1, 0], R[0, 0])), atol=1e-6)


def test_conf_per_floor_and_names():
    conf = V.resolve_conf({"distance": 1.0, "floors": {"DUC2": {"distance": 0.5, "yaws": [0, 90]}}})
    assert V.floor_conf(conf, "DUC1")["distance"] == 1.0 and V.floor_conf(conf, "DUC2")["distance"] == 0.5
    with pytest.raises(ValueError, match="unknown"):
        V.resolve_conf({"distanse": 1.0})
    assert V.virtual_name("DUC1", "024", "front", 150) == "virtual/DUC1/024/DUC_virtual_024_front_150.jpg"
    assert V.virtual_name("DUC1", "024", "left", 30, -30) == "virtual/DUC1/024/DUC_virtual_024_left_30_-30.jpg"


def test_behind_wall_is_rejected(dataset):
    scene = S.build_floor("tiny", TINY_SEED, "DUC1")
    scan_id, world_from_scan = scene.scans[0]
    c = world_from_scan[:3, 3]
    a = np.radians(np.arange(0, 360, 5))
    dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
    hit = scene.raycast(c, dirs + [0, 0, 1e-6])  # exactly horizontal rays miss everything in Scene.raycast
    kinds = np.array([scene.kind[i] if i >= 0 else "" for i in hit["box_id"]])
    ok = np.flatnonzero((kinds == "wall") & (hit["depth"] > 1.0) & (hit["depth"] < 5.0))
    i = ok[np.argmin(hit["depth"][ok])]
    camera = S.cutout_camera("tiny")
    validator = V.ViewValidator(dataset, {"min_coverage": 0.0})

    behind = c + (hit["depth"][i] + 0.5) * dirs[i]  # 0.35 m past a 0.15 m wall
    view = {"name": "virtual/behind.jpg", "camera": camera, "floor": "DUC1", "scan": scan_id,
            "cam_from_world": V.virtual_pose(behind, np.degrees(a[i]) + 180)}  # even looking back into the room
    r = validator.check(view)
    assert not r["valid"] and not r["free"] and "blocked" in r["reason"], r
    assert not V.is_valid(view, dataset)

    before = c + 0.5 * (hit["depth"][i] - 0.5) * dirs[i]  # in the room, on the same ray: free
    r = validator.check({**view, "cam_from_world": V.virtual_pose(before, np.degrees(a[i]))})
    assert r["free"], r


def test_own_pose_is_valid(dataset):
    for floor, scan in dataset.scans():
        names = [n for n in dataset.database_names([floor]) if parse_cutout_name(n).scan == scan
                 and parse_cutout_name(n).pitch == 0]
        best = max(names, key=lambda n: np.isfinite(dataset.world_xyz(n)).all(-1).mean())
        camera, T, _ = dataset.cutout_pose(best)
        view = {"name": "virtual/own.jpg", "camera": camera, "cam_from_world": T, "floor": floor, "scan": scan}
        r = V.check_view(view, dataset)
        assert r["valid"] and r["coverage"] > 0.9, (best, r)


def test_filter_valid_report(dataset, views):
    kept, report = V.filter_valid(views[::8], dataset)
    assert report["total"] == len(views[::8]) and report["kept"] == len(kept)
    for st in report["floors"].values():
        assert st["kept"] + st["not_free"] + st["low_coverage"] == st["total"]
    assert {v["name"] for v in kept} == {n for n, r in report["views"].items() if r["valid"]}
    # a pluggable coverage: nothing covered, nothing kept
    kept, report = V.filter_valid(views[:12], dataset, coverage=lambda view: 0.0)
    assert kept == [] and report["kept"] == 0


def test_poses_file_round_trip(tmp_path, views):
    some = views[::17]
    for fname in ("poses.txt", "poses.json"):
        path = V.write_poses_file(tmp_path / fname, some)
        back = V.poses_from_file(path)
        assert [v["name"] for v in back] == [v["name"] for v in some]
        for a, b in zip(some, back):
            assert b["camera"] == a["camera"] and (b["floor"], b["scan"]) == (a["floor"], a["scan"])
            assert np.allclose(a["cam_from_world"], b["cam_from_world"], atol=1e-12)
    # lines without a camera take the default; names get the virtual/ prefix
    camera = S.cutout_camera("tiny")
    (tmp_path / "plain.txt").write_text("# my poses\nDUC1/001/a.jpg 1 0 0 0 0 0 0\n\nb.jpg 0 1 0 0 1 2 3\n")
    back = V.poses_from_file(tmp_path / "plain.txt", camera=camera)
    assert [v["name"] for v in back] == ["virtual/DUC1/001/a.jpg", "virtual/b.jpg"]
    assert back[0]["floor"] == "DUC1" and back[0]["scan"] == "001" and back[1]["floor"] is None
    assert np.allclose(back[1]["cam_from_world"][:3, 3], [1, 2, 3])


@pytest.mark.parametrize("text,match", [
    ("a.jpg 1 0 0 0 0 0 0 SIMPLE_PINHOLE 160 120 100 80 60\nb.jpg 1 0 0 0 0 0\n", r":2: expected 'name qw"),
    ("a.jpg 1 0 0 0 0 0 0 SIMPLE_PINHOLE 160 120 100 80 60\n\nb.jpg 1 0 0 x 0 0 0 PINHOLE 1 1 1 1 1 1\n",
     r":3: non-numeric pose"),
    ("a.jpg 1 0 0 0 0 0 0 OPENCV 160 120 100 80 60 0 0 0 0\n", r":1: camera model 'OPENCV'"),
    ("a.jpg 1 0 0 0 0 0 0 PINHOLE 160 120 100 80 60\n", r":1: camera PINHOLE needs 4"),
    ("a.jpg 0 0 0 0 0 0 0 SIMPLE_PINHOLE 160 120 100 80 60\n", r":1: zero quaternion"),
    ("a.jpg 1 0 0 0 0 0 0\n", r":1: no camera on the line"),
    ("a.jpg 1 0 0 0 0 0 0 SIMPLE_PINHOLE 160 120 100 80 60\na.jpg 1 0 0 0 1 0 0 SIMPLE_PINHOLE 160 120 100 80 60\n",
     r"appears twice"),
])
def test_bad_text_files(tmp_path, text, match):
    path = tmp_path / "bad_poses.txt"
    path.write_text(text)
    with pytest.raises(FormatError, match=re.escape(str(path)) + ".*" + match if match.startswith(":") else match):
        V.poses_from_file(path)


def test_bad_json_files(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('[\n {"name": "a.jpg",\n  "camera": }\n]')
    with pytest.raises(FormatError, match=re.escape(f"{path}:3: not valid JSON")):
        V.poses_from_file(path)
    path.write_text('[{"name": "a.jpg", "camera": {"model": "SIMPLE_PINHOLE", "width": 160, "height": 120, '
                    '"params": [100, 80, 60]}, '
                    '"cam_from_world": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}]')
    with pytest.raises(FormatError, match=re.escape(f"{path}: views[0] (a.jpg): cam_from_world must be a rigid")):
        V.poses_from_file(path)
    path.write_text('{"views": [{"name": "a.jpg", "qvec": [1, 0, 0, 0], "tvec": [0, 0, 0]}]}')
    with pytest.raises(FormatError, match="no camera"):
        V.poses_from_file(path)
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        V.poses_from_file(tmp_path / "missing.txt")
