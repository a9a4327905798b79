"""The ``sequences`` preset: training sequences only, in the ScanNet layout the trainer reads, through buildings no
InLoc-layout preset has; deterministic whatever the workers, resumable after a kill, extendable scene by scene."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from hloc_rendernet import train, train_data
from hloc_rendernet.datasets import synthetic
from hloc_rendernet.datasets.scannet import list_scenes
from hloc_rendernet.datasets.synthetic import layout, sequences, writers

# Two scenes of five frames at a small resolution: the preset's code paths in a few seconds.
SEQ = {"base": "sequences", "scannet_scenes": 2, "scannet_frames": 5, "scannet_color_size": (64, 48),
       "scannet_depth_size": (32, 24)}
SEED = 5
LOOK = writers._phone_look  # drawn once per frame rendered


def _hashes(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    return synthetic.main(tmp_path_factory.mktemp("sequences") / "data", SEQ, seed=SEED, workers=1)


def _count_frames(monkeypatch, die_after=None) -> dict:
    """Count the frames rendered (their look is drawn once per frame); raise as a kill would after die_after."""
    calls = {"n": 0}

    def counting(*args, **kwargs):
        if die_after is not None and calls["n"] >= die_after:
            raise KeyboardInterrupt("killed")
        calls["n"] += 1
        return LOOK(*args, **kwargs)

    monkeypatch.setattr(writers, "_phone_look", counting)
    return calls


def test_only_the_scannet_layout_the_trainer_reads(seq):
    assert sorted(p.name for p in seq.iterdir()) == ["scannet", synthetic.MARKER]
    marker = json.loads((seq / synthetic.MARKER).read_text())
    assert marker["preset"] == "custom-sequences" and marker["seed"] == SEED
    assert marker["config"]["sequences_only"] and marker["config"]["scannet_scenes"] == 2
    scenes = list_scenes(seq / "scannet")
    assert [s.name for s in scenes] == ["scene0000_00", "scene0001_00"]
    for s in scenes:
        assert s.frame_ids() == list(range(5))
        cam = s.camera(0)
        assert (cam["width"], cam["height"]) == (64, 48)
        depth = cv2.imread(str(seq / "scannet" / s.name / "depth/0.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (24, 32) and (depth > 0).mean() > 0.5
    # the trainer's reader, as data.scannet_dir
    conf = train.load_conf({"data": {"scannet_dir": str(seq / "scannet"), "val_split": "scenes"}})
    views, groups, orders, is_train, is_val, _ = train_data._scannet_frames(conf)
    assert len(views) == 10 and sorted(set(groups.tolist())) == [0, 1]
    assert is_train.sum() == 5 and is_val.sum() == 5


def test_trainer_generates_it_from_data_synthetic(seq, tmp_path):
    """data.synthetic: {preset, seed} with a missing scannet_dir generates the sequences there: scene 0's bytes are
    the fixture's (one scene: no worker process to start); with more scenes asked, the folder is completed."""
    root = tmp_path / "gen" / "scannet"
    preset = {**SEQ, "scannet_scenes": 1}
    conf = train.load_conf({"data": {"scannet_dir": str(root), "synthetic": {"preset": preset, "seed": SEED},
                                     "val_split": "frames"}})
    views, *_ = train_data._scannet_frames(conf)
    assert len(views) == 5
    assert _hashes(root / "scene0000_00") == _hashes(seq / "scannet" / "scene0000_00")
    # an existing folder of fewer scenes (or an unfinished one) is completed, not refused: the fixture's bytes
    conf["data"]["synthetic"]["preset"] = {**SEQ, "scannet_scenes": 2}
    views, *_ = train_data._scannet_frames(conf)
    assert len(views) == 10 and _hashes(root.parent) == _hashes(seq)


def test_buildings_are_not_the_benchmarks(seq):
    heights = sequences.storey_heights((2.5, 3.5))
    assert len(heights) == 19 and not set(np.round(heights, 2)) & {2.7, 3.0}
    assert set(sequences.BENCHMARK_HEIGHTS) == {float(s["height"]) for s in layout.FLOOR_STYLES.values()}
    _, knobs = synthetic.resolve_preset("sequences")
    drawn = [synthetic.sequence_building(knobs, seed, k) for seed in (0, SEED) for k in range(6)]
    for scene, own in drawn:
        assert scene.height not in sequences.BENCHMARK_HEIGHTS
        assert scene.name.startswith("sequences-scene")
        ceilings = [lo[2] for lo, kind in zip(scene.lo, scene.kind) if kind == "ceiling"]
        assert np.allclose(ceilings, scene.height)
    # drawn per scene: rooms, storey heights and building knobs vary from one scene to the next
    assert len({own["rooms"] for _, own in drawn}) > 2 and len({s.height for s, _ in drawn}) > 3
    assert len({round(own["texture_repeat_prob"], 6) for _, own in drawn}) == len(drawn)
    with pytest.raises(ValueError, match="benchmark floors"):
        sequences.storey_heights(3.0)
    with pytest.raises(ValueError, match="only ScanNet-layout"):
        synthetic.build_floor("sequences", 0, "DUC1")


def test_workers_do_not_change_the_bytes(seq, tmp_path):
    """Two worker processes (one scene each) write what one process writes."""
    again = synthetic.main(tmp_path / "w2", SEQ, seed=SEED, workers=2)
    assert _hashes(again) == _hashes(seq)
    other = synthetic.main(tmp_path / "seed", SEQ, seed=SEED + 1, workers=1)
    h0, h1 = _hashes(seq), _hashes(other)
    assert sum(h0[k] != h1[k] for k in h0 if k.endswith(".jpg")) == 10


def test_killed_run_resumes_to_the_same_bytes(seq, tmp_path, monkeypatch):
    out = tmp_path / "killed"
    _count_frames(monkeypatch, die_after=7)  # scene 0 done, 2 frames of scene 1
    with pytest.raises(KeyboardInterrupt):
        synthetic.main(out, SEQ, seed=SEED, workers=1)
    assert (out / synthetic.PARTIAL_MARKER).exists() and not (out / synthetic.MARKER).exists()
    with pytest.raises(FileNotFoundError, match="unfinished synthetic generation"):
        list_scenes(out / "scannet")  # the trainer would read half a dataset
    calls = _count_frames(monkeypatch)
    synthetic.main(out, SEQ, seed=SEED, workers=1)
    assert calls["n"] == 3  # only the frames not written before the kill
    assert _hashes(out) == _hashes(seq)
    synthetic.main(out, SEQ, seed=SEED, workers=1)  # complete: nothing to do
    assert calls["n"] == 3


def test_more_or_fewer_scenes_keep_the_ones_written(seq, tmp_path, monkeypatch):
    out = tmp_path / "grow"
    synthetic.main(out, {**SEQ, "scannet_scenes": 1}, seed=SEED, workers=1)
    calls = _count_frames(monkeypatch)
    synthetic.main(out, SEQ, seed=SEED, workers=1)  # a second scene: the first is kept
    assert calls["n"] == 5
    assert _hashes(out) == _hashes(seq)
    synthetic.main(out, {**SEQ, "scannet_scenes": 1}, seed=SEED, workers=1)
    assert calls["n"] == 5 and [s.name for s in list_scenes(out / "scannet")] == ["scene0000_00"]
    assert json.loads((out / synthetic.MARKER).read_text())["config"]["scannet_scenes"] == 1
    # other frames per scene: another dataset, made again from scratch
    synthetic.main(out, {**SEQ, "scannet_frames": 4}, seed=SEED, workers=1)
    assert [s.frame_ids() for s in list_scenes(out / "scannet")] == [list(range(4))] * 2


def test_wrong_or_partial_folders_are_refused(seq, tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a synthetic dataset of preset"):
        synthetic.main(user, SEQ, seed=SEED)
    with pytest.raises(FileExistsError):
        synthetic.main(seq, SEQ, seed=SEED + 1)  # a complete dataset of another seed
    with pytest.raises(ValueError, match="Unknown synthetic preset knobs"):
        synthetic.resolve_preset({"base": "sequences", "cutout_size": (64, 48)})
    with pytest.raises(ValueError, match="scannet_rooms"):
        synthetic.main(tmp_path / "bad", {**SEQ, "scannet_rooms": (5, 3)}, seed=SEED, workers=1)
    assert not (tmp_path / "bad").exists()  # checked before anything is written
    broken = tmp_path / "broken" / "scene0000_00"
    for sub in ("color", "depth", "intrinsic"):
        (broken / sub).mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="pose"):
        list_scenes(broken.parent)
