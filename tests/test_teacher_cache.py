"""The teacher cache (issue 16): loaded frames are the computed ones bit for bit, a run with the cache trains as one
without, a later run does not call the teacher, another record is refused, corrupt and partial files are handled."""

import logging
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch

from hloc_rendernet import io, provenance
from hloc_rendernet import teacher_cache as C
from hloc_rendernet import train as T
from hloc_rendernet import train_data as D
from hloc_rendernet.provenance import ProvenanceError

from test_train import _conf, _params

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@contextmanager
def _log(caplog):
    log = logging.getLogger("hloc_rendernet")  # propagate is off: hand caplog's handler to it
    log.addHandler(caplog.handler)
    try:
        yield
    finally:
        log.removeHandler(caplog.handler)


@pytest.fixture(scope="module")
def teacher():
    return T.get_model("xfeat")({"name": "xfeat", "max_keypoints": 256, "dense": True, "normalize_dense": False}).eval()


def _frames(dataset, teacher, disk=None):
    conf = T.load_conf(_conf(dataset))
    views, groups, orders, train_m, *_ = D._scannet_frames(conf)
    return D.FrameSet(views, groups, orders, (160, 120), teacher, "cpu", disk=disk), np.flatnonzero(train_m)


def _disk(folder, teacher, dataset, size=(160, 120), overwrite=False):
    return C.TeacherCache(folder, C.record(teacher, size, "cpu", dataset / "scannet"), "cpu", overwrite)


def _same_bits(x, y) -> bool:
    """Same dtype, shape and bytes (NaN where the other has NaN: XYZ has them)."""
    x, y = (np.asarray(v.cpu()) if isinstance(v, torch.Tensor) else np.asarray(v) for v in (x, y))
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def _equal_records(a: dict, b: dict):
    sa, sb = a["source"], b["source"]
    for key in ("image", "xyz", "dense", "keypoints", "scores", "descriptors", "cam_from_world"):
        assert _same_bits(getattr(sa, key), getattr(sb, key)), key
    assert sa.camera == sb.camera and a["camera"] == b["camera"]
    assert all(_same_bits(a[k], b[k]) for k in ("dense", "global", "_input", "cam_from_world"))


def test_loaded_records_are_the_computed_ones_bit_for_bit(tiny, teacher, tmp_path, monkeypatch):
    plain, idx = _frames(tiny, teacher)
    cold, _ = _frames(tiny, teacher, _disk(tmp_path / "cache", teacher, tiny))
    idx = idx[:4]
    gm = T._global_model(T.load_conf(_conf(tiny)), "pretrain", tmp_path / "gm", plain, idx, 0)
    for frames in (plain, cold):
        frames.set_global_model(gm)
    computed = [plain.record(i) for i in idx]
    for i, rec in zip(idx, computed):
        _equal_records(rec, cold.record(i))
    assert cold.disk.computed == len(idx) and not list((tmp_path / "cache").glob("*.h5"))  # written at close
    cold.close()
    assert len(list((tmp_path / "cache").glob(C.SHARD_GLOB))) == 1

    def no_teacher(self, i):
        raise AssertionError(f"the teacher ran on cached frame {self.views[i].name}")

    monkeypatch.setattr(D.FrameSet, "teacher_outputs", no_teacher)
    warm, _ = _frames(tiny, teacher, _disk(tmp_path / "cache", teacher, tiny))
    warm.set_global_model(gm)
    for i, rec in zip(idx, computed):
        _equal_records(rec, warm.record(i))
    assert warm.disk.loaded == len(idx) and warm.disk.computed == 0
    warm.close()
    assert len(list((tmp_path / "cache").glob(C.SHARD_GLOB))) == 1  # nothing new: no new shard


@pytest.mark.slow
def test_training_with_the_teacher_cache_is_bit_identical_and_a_second_run_skips_the_teacher(tiny, tmp_path,
                                                                                             monkeypatch):
    calls = []
    teacher_outputs = D.FrameSet.teacher_outputs

    def spy(self, i):
        calls.append(self.views[i].name)
        return teacher_outputs(self, i)

    monkeypatch.setattr(D.FrameSet, "teacher_outputs", spy)

    def run(out, resume=False, **cache):
        calls.clear()
        conf = _conf(tiny)
        conf["cache"] = cache
        return T.main(conf, tmp_path / out, resume=resume)

    plain = _params(run("plain", teacher=False))
    computed = len(calls)
    shared = tmp_path / "shared-cache"
    cold = _params(run("cold", teacher=True, dir=str(shared)))
    assert len(calls) == computed and len(list(shared.glob(f"pretrain-*/{C.SHARD_GLOB}"))) == 1
    warm = _params(run("warm", teacher=True, dir=str(shared)))  # another run folder, the same cache
    assert calls == []
    # the default place, the stage folder: interrupted after one step, then resumed
    conf = _conf(tiny, max_steps=1)
    conf["cache"] = {"teacher": True}
    T.main(conf, tmp_path / "part")
    assert list((tmp_path / "part" / "pretrain" / T.TEACHER_CACHE).glob(C.SHARD_GLOB))
    resumed = _params(run("part", resume=True, teacher=True))
    for params in (cold, warm, resumed):
        assert params.keys() == plain.keys() and all(torch.equal(plain[k], params[k]) for k in plain)


def test_a_cache_of_another_record_is_refused_with_the_shard_and_the_difference(tiny, teacher, tmp_path, caplog):
    folder = tmp_path / "cache"
    frames, idx = _frames(tiny, teacher, _disk(folder, teacher, tiny))
    frames.record(idx[0])
    frames.close()
    (shard,) = folder.glob(C.SHARD_GLOB)
    with pytest.raises(ProvenanceError) as e:
        _disk(folder, teacher, tiny, size=(80, 60))
    msg = str(e.value)
    assert str(shard) in msg and "conf.image_size was [160,120], now [80,60]" in msg
    assert f"delete {folder}" in msg and "cache.dir" in msg and "--overwrite" in msg
    other = T.get_model("xfeat")({"name": "xfeat", "max_keypoints": 128, "dense": True,
                                  "normalize_dense": False}).eval()
    with pytest.raises(ProvenanceError, match="conf.teacher.max_keypoints was 256, now 128"):
        _disk(folder, other, tiny)
    with pytest.raises(ProvenanceError, match="inputs.dataset.root"):
        C.TeacherCache(folder, C.record(teacher, (160, 120), "cpu", tmp_path), "cpu")
    assert shard.exists()  # refused, never deleted
    # train refuses it before any step: here the stage folder's cache (the default place), made at 160 x 120
    conf = _conf(tiny)
    conf["data"]["image_size"] = [80, 60]
    conf["cache"] = {"teacher": True}
    stage_cache = tmp_path / "run" / "pretrain" / T.TEACHER_CACHE
    stage_cache.parent.mkdir(parents=True)
    folder.rename(stage_cache)
    with pytest.raises(ProvenanceError, match="conf.image_size was"):
        T.main(conf, tmp_path / "run")
    assert not (tmp_path / "run" / "pretrain" / T.CHECKPOINT).exists()
    # with cache.dir, caches of other records live in other folders (named by the record's hash), never met
    record = C.record(teacher, (80, 60), "cpu", tiny / "scannet")
    assert C.record_key(record) != C.record_key(C.record(teacher, (160, 120), "cpu", tiny / "scannet"))
    shared_conf = T.load_conf({**conf, "cache": {"teacher": True, "dir": str(tmp_path / "shared")}})
    shared = T.stage_teacher_cache("pretrain", shared_conf, tmp_path, {"image_size": [80, 60]}, teacher,
                                   torch.device("cpu"))
    assert shared.folder == tmp_path / "shared" / f"pretrain-{C.record_key(record)}"
    # overwrite replaces it
    with _log(caplog):
        disk = _disk(stage_cache, teacher, tiny, size=(80, 60), overwrite=True)
    assert "replacing it" in caplog.text and not list(stage_cache.glob(C.SHARD_GLOB))
    disk.close()


class _Teacher(torch.nn.Module):
    """A stand-in local teacher: a conf and weights (what the record names)."""

    def __init__(self, k=1):
        super().__init__()
        self.conf = {"name": "fake", "k": k}
        self.layer = torch.nn.Linear(2, 2)
        with torch.no_grad():
            self.layer.weight.fill_(float(k))
            self.layer.bias.zero_()


def _view(tmp_path, name="scene/color/0.jpg", pixel=0):
    image = tmp_path / f"img{pixel}.jpg"
    image.write_bytes(bytes([pixel]) * 64)
    return SimpleNamespace(name=name, image_path=image, camera={"model": "PINHOLE", "width": 8, "height": 6,
                                                                "params": [8.0, 8.0, 4.0, 3.0]},
                           cam_from_world=np.eye(4))


def _arrays(seed=0):
    g = np.random.default_rng(seed)
    return {"image": g.integers(0, 255, (6, 8, 3), dtype=np.uint8), "xyz": g.random((6, 8, 3), np.float32),
            "keypoints": g.random((5, 2), np.float32), "scores": g.random(5, np.float32),
            "descriptors": g.random((4, 5), np.float32), "dense": g.random((4, 1, 1), np.float32)}


def _fake_cache(folder, tmp_path, overwrite=False):
    return C.TeacherCache(folder, C.record(_Teacher(), (8, 6), "cpu", tmp_path), "cpu", overwrite)


def test_corrupt_partial_and_stale_entries_are_handled(tmp_path, caplog, monkeypatch):
    folder = tmp_path / "cache"
    view = _view(tmp_path)
    check = C.view_check(view, (8, 6))
    disk = _fake_cache(folder, tmp_path)
    disk.put(view.name, _arrays(), check)
    disk.put_global("abc", view.name, np.ones(3, np.float32), SimpleNamespace(kind="gem", fitted_on="x"))
    disk.close()
    (shard,) = folder.glob(C.SHARD_GLOB)
    # a stale partial of a killed writer is removed; the frame and its descriptor are read back exactly
    stale = folder / ("part-1.h5" + io.H5_PARTIAL_SUFFIX)
    stale.write_bytes(b"half a shard")
    disk = _fake_cache(folder, tmp_path)
    assert not stale.exists()
    got = disk.get(view.name, check)
    assert all(_same_bits(got[k], v) for k, v in _arrays().items())
    assert np.array_equal(disk.get_global("abc", view.name, 3), np.ones(3))
    assert disk.get_global("x", view.name, 3) is None  # of another model
    assert disk.get_global("abc", view.name, 4) is None  # of another dimension: computed again
    # a frame whose image, camera or pose changed is computed again
    with _log(caplog):
        assert disk.get(view.name, {**check, "image_sha256": "0" * 64}) is None
    assert "another image file" in caplog.text and str(shard) in caplog.text
    disk.close()
    # a frame group missing an array (a shard edited by hand): computed again, written to a new shard that supersedes it
    with h5py.File(shard, "a") as fd:
        del fd[view.name]["xyz"]
    disk = _fake_cache(folder, tmp_path)
    caplog.clear()
    with _log(caplog):
        assert disk.get(view.name, check) is None
    assert "has no ['xyz']" in caplog.text and "computing it again" in caplog.text
    disk.put(view.name, _arrays(1), check)
    disk.close()
    disk = _fake_cache(folder, tmp_path)
    assert np.array_equal(disk.get(view.name, check)["xyz"], _arrays(1)["xyz"])
    # a read that fails during training (here: its shard's handle gone) computes the frame again, no h5py error
    for fd in disk._shards.values():
        fd.close()
    caplog.clear()
    with _log(caplog):
        assert disk.get(view.name, check) is None
    assert "cannot be read" in caplog.text
    disk.close()
    # a truncated shard: a clear error naming it at open (before any training step)
    shard.write_bytes(shard.read_bytes()[:200])
    with pytest.raises(io.FormatError, match=f"teacher cache shard {shard} cannot be read.*delete it"):
        _fake_cache(folder, tmp_path)
    shard.unlink()
    # an HDF5 file without our record: never used nor deleted, even with overwrite
    with h5py.File(folder / "part-mine.h5", "w") as fd:
        fd["x"] = 1
    for overwrite in (False, True):
        with pytest.raises(ProvenanceError, match="not a teacher cache shard of hloc_rendernet"):
            _fake_cache(folder, tmp_path, overwrite)
    assert (folder / "part-mine.h5").exists()


def test_a_shard_that_cannot_be_written_leaves_the_run_going(tmp_path, caplog, monkeypatch):
    def full(*args, **kwargs):
        raise OSError("No space left on device")

    monkeypatch.setattr(io, "atomic_h5", full)
    view = _view(tmp_path)
    disk = _fake_cache(tmp_path / "cache", tmp_path)
    disk.put(view.name, _arrays(), C.view_check(view, (8, 6)))
    with _log(caplog):
        disk.close()
    assert "Could not write the teacher cache" in caplog.text and "No space left" in caplog.text
    assert not list((tmp_path / "cache").glob("*"))


def test_another_environment_is_used_with_a_warning(tmp_path, caplog, monkeypatch):
    view = _view(tmp_path)
    disk = _fake_cache(tmp_path / "cache", tmp_path)
    disk.put(view.name, _arrays(), C.view_check(view, (8, 6)))
    disk.close()
    env = C.environment("cpu")
    monkeypatch.setattr(C, "environment", lambda device: {**env, "threads": env["threads"] + 1})
    with _log(caplog):
        disk = _fake_cache(tmp_path / "cache", tmp_path)
    assert "another setting (threads was" in caplog.text and disk.get(view.name, C.view_check(view, (8, 6)))
    disk.close()


def test_the_record_names_the_teacher_weights_and_global_models_are_told_apart(tmp_path):
    a, b = _Teacher(), _Teacher()
    with torch.no_grad():
        b.layer.weight[0, 0] += 1
    ra, rb = (C.record(t, (8, 6), "cpu", tmp_path) for t in (a, b))
    assert ra["conf"] == rb["conf"] and not provenance.same(ra, rb)
    assert provenance.first_difference(ra["inputs"], rb["inputs"]).startswith("teacher_weights")
    assert C.record(a, (8, 6), "cuda", tmp_path)["conf"]["device"] == "cuda"
    from hloc_rendernet.teachers.global_descriptors import GlobalModel
    g = np.random.default_rng(0)
    inputs = [g.random((64, 4, 5), np.float32) for _ in range(8)]
    m1 = GlobalModel({"name": "gem"}).fit(inputs)
    m2 = GlobalModel({"name": "gem"}).fit(inputs[1:])
    assert C.global_model_id(m1) != C.global_model_id(m2)
    m2 = GlobalModel.load(m1.save(tmp_path / "m.npz"))
    assert C.global_model_id(m1) == C.global_model_id(m2)  # saved and loaded: the same model
    Path(tmp_path / "m.npz").unlink()


def test_the_pipeline_training_runs_share_one_teacher_cache(tmp_path, monkeypatch):
    from pipelines import rendernet as P

    seen = []
    monkeypatch.setattr(T, "main", lambda conf, run_dir, resume, overwrite: seen.append(conf["cache"]["dir"]))
    monkeypatch.setattr(P, "trained_checkpoint", lambda outputs, key: None)
    monkeypatch.setattr(P, "train_conf", lambda *args, **kwargs: T.load_conf({}))
    P.train_checkpoints(tmp_path, tmp_path / "out", tmp_path / "model.npz")
    assert seen == [str(tmp_path / "out" / P.TEACHER_CACHE)] * 2  # RenderNet's run, then RenderImageNet's
    seen.clear()
    monkeypatch.setattr(P, "train_conf", lambda *args, **kwargs: T.load_conf({"cache": {"dir": "mine"}}))
    P.train_checkpoints(tmp_path, tmp_path / "out", tmp_path / "model.npz", which=("finetune",))
    assert seen == ["mine"]  # a conf's own cache.dir is kept
