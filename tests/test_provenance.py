"""Provenance records (issue 18): reuse under a matching record, a one-line refusal otherwise, --overwrite, and
files that are not ours never touched. Fast cases on small inputs; the pipeline case on the tiny preset."""

import json

import h5py
import numpy as np
import pytest

from hloc_rendernet import evaluate, extract_features, match_features, pairs_from_retrieval, provenance
from hloc_rendernet.io import atomic_h5, write_group
from hloc_rendernet.provenance import ProvenanceError

CONF = {**extract_features.confs["xfeat"], "model": {**extract_features.confs["xfeat"]["model"], "max_keypoints": 256},
        "preprocessing": {"grayscale": False, "resize_max": 160}}


@pytest.fixture(scope="module")
def small(tiny_dataset_of, tmp_path_factory):
    root = tiny_dataset_of(0)
    names = sorted(p.relative_to(root).as_posix() for p in (root / "query").rglob("*.JPG"))[:2]
    out = tmp_path_factory.mktemp("prov")
    feats = extract_features.main(CONF, root, out, image_list=names)
    return {"root": root, "names": names, "out": out, "feats": feats}


def _one_line(e):
    assert "\n" not in str(e.value)
    return str(e.value)


def test_record_refuse_reuse_overwrite(tmp_path):
    path = tmp_path / "x.txt"
    a = provenance.make_record("step", {"k": 1}, {"i": "sha256:0"})
    b = provenance.make_record("step", {"k": 2}, {"i": "sha256:0"})
    assert provenance.prepare(path, a) == "new"
    provenance.write_text(path, "hello\n", a)
    assert provenance.prepare(path, a) == "reuse"
    with pytest.raises(ProvenanceError) as e:
        provenance.prepare(path, b)
    msg = _one_line(e)
    assert str(path) in msg and "conf.k was 1, now 2" in msg and "--overwrite" in msg
    assert provenance.prepare(path, b, overwrite=True) == "new" and not path.exists()
    # overwrite recomputes a file of ours with an equal record too (once per process: what this process made under
    # the record is reused), except where the caller keeps it (recompute=False: eval.json's rows of other runs)
    provenance.write_text(path, "hello\n", b)
    assert provenance.prepare(path, b, overwrite=True) == "reuse"
    provenance._made.clear()  # as in another process
    assert provenance.prepare(path, b, overwrite=True, recompute=False) == "reuse" and path.exists()
    assert provenance.prepare(path, b, overwrite=True) == "new" and not path.exists()
    # another step's file, a file without a record and an edited file: refused even with overwrite
    provenance.write_text(path, "hello\n", a)
    with pytest.raises(ProvenanceError, match="written by hloc_rendernet's step, not by other"):
        provenance.prepare(path, provenance.make_record("other", {}, {}), overwrite=True)
    path.write_text("edited\n")
    with pytest.raises(ProvenanceError, match="changed after"):
        provenance.prepare(path, a, overwrite=True)
    user = tmp_path / "user.txt"
    user.write_text("mine\n")
    with pytest.raises(ProvenanceError, match="no hloc_rendernet provenance record"):
        provenance.prepare(user, a, overwrite=True)
    assert user.read_text() == "mine\n"


def test_case1_changed_option_refused_downstream(small, tmp_path):
    """Obs. 1: matches record the features they were made from, so features made otherwise are refused."""
    feats, names = small["feats"], small["names"]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n")
    matches = tmp_path / "matches.h5"
    match_features.main(match_features.confs["NN-mutual"], pairs, feats, matches=matches)
    other = extract_features.main(extract_features.with_resize_max(CONF, 128), small["root"], tmp_path,
                                  image_list=names)
    with pytest.raises(ProvenanceError) as e:
        match_features.main(match_features.confs["NN-mutual"], pairs, other, matches=matches)
    assert str(matches) in _one_line(e) and "inputs.features" in str(e.value)
    from hloc_rendernet import localize
    with pytest.raises(ProvenanceError, match="not made from features file"):  # obs. 4: localize checks it too
        localize.check_inputs(pairs, other, matches)
    match_features.main(match_features.confs["NN-mutual"], pairs, other, matches=matches, overwrite=True)
    localize.check_inputs(pairs, other, matches)


@pytest.mark.slow
def test_case3_other_dataset_refused(small, tiny_dataset_of, tmp_path):
    """Obs. 3: an outputs folder of another dataset: the features' record names the dataset root."""
    other_root = tiny_dataset_of(1)
    with pytest.raises(ProvenanceError) as e:
        extract_features.main(CONF, other_root, small["out"], image_list=small["names"][:1])
    assert "inputs.images.root" in _one_line(e) and str(small["feats"]) in str(e.value)


def test_case5_6_user_files_never_touched(small, tmp_path):
    """Obs. 5 / 6: a hand-made pairs file, a user's HDF5 named like ours, a user's eval.json are refused."""
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a b\n")
    with h5py.File(tmp_path / "global.h5", "w") as fd:
        write_group(fd, small["names"][0], {"global_descriptor": np.ones(4, np.float32)})
        write_group(fd, small["names"][1], {"global_descriptor": np.ones(4, np.float32)})
    with pytest.raises(ProvenanceError, match="pairs.txt exists but has no hloc_rendernet provenance"):
        pairs_from_retrieval.main(tmp_path / "global.h5", pairs, 1, overwrite=True)
    assert pairs.read_text() == "a b\n"
    user_h5 = tmp_path / "feats-xfeat-n4096-r160.h5"
    with h5py.File(user_h5, "w") as fd:
        fd["x"] = 1
    with pytest.raises(ProvenanceError, match="no hloc_rendernet provenance"):
        extract_features.main(CONF, small["root"], feature_path=user_h5, image_list=small["names"], overwrite=True)
    eval_json = tmp_path / "eval.json"
    eval_json.write_text('{"mine": 1}')
    res = {"all": {"recall": [1, 2, 3], "median_position_m": 0, "median_rotation_deg": 0, "failures": 0,
                   "num_queries": 1}}
    with pytest.raises(ProvenanceError, match="eval.json exists but has no"):
        evaluate.write_json(eval_json, "Baseline", res, overwrite=True)
    assert json.loads(eval_json.read_text()) == {"mine": 1}
    # ours: rows are merged whatever they are (the record names the gt, not the rows)
    ours = tmp_path / "ours.json"
    evaluate.write_json(ours, "A", res)
    evaluate.write_json(ours, "B", res)
    assert set(json.loads(ours.read_text())) == {"thresholds", "A", "B"}


def test_derived_entry_and_ancestors(tmp_path):
    """Obs. 2: a build appended to a copy changes its identity; matches made before remain acceptable."""
    base = provenance.make_record("extract_features", {"a": 1}, {})
    build_a = provenance.make_record("build_virtual_db", {"m": 1}, {"checkpoint": "sha256:a"})
    build_b = provenance.make_record("build_virtual_db", {"m": 1}, {"checkpoint": "sha256:b"})
    with_a = provenance.with_derived(base, build_a)
    assert provenance.ancestors(with_a)[0] == "record:" + provenance.record_hash(base)
    assert provenance.ancestors(with_a)[-1] == "record:" + provenance.record_hash(with_a)
    b_hash = provenance.record_hash(provenance.with_derived(base, build_b))
    assert "record:" + b_hash not in provenance.ancestors(with_a)
    assert provenance.first_difference(build_a, build_b).startswith("inputs.checkpoint was sha256:a, now sha256:b")


def test_atomic_h5_keeps_record_and_checkpoints(tmp_path):
    path = tmp_path / "f.h5"
    rec = provenance.make_record("extract_features", {}, {})
    with atomic_h5(path, rec, interval_s=0) as out:
        for i in range(3):
            write_group(out.fd, f"g{i}", {"x": np.arange(i + 1)})
            out.tick()
            assert path.exists()  # checkpointed
    assert provenance.read_record(path) == rec and not path.with_name("f.h5.partial").exists()
    with pytest.raises(RuntimeError):
        with atomic_h5(path, rec) as out:
            write_group(out.fd, "g3", {"x": np.arange(2)})
            raise RuntimeError("boom")
    with h5py.File(path, "r") as fd:
        assert sorted(fd) == ["g0", "g1", "g2", "g3"]  # a Python exception commits the complete groups


def test_pose_cache_carries_a_record_and_refuses_a_users_file(small, tmp_path):
    """Obs. 6: inloc-cutout-poses.json: ours carries a record; a user's file of that name (or an unreadable one) is
    refused and left as it is; ours of another pose-recovery version is recomputed."""
    from hloc_rendernet.datasets import cutout_poses
    from hloc_rendernet.datasets import inloc as inloc_mod
    path = tmp_path / cutout_poses.POSE_CACHE_FILE
    cache = cutout_poses._PoseCache(path, small["root"])
    cache.put("database/cutouts/x.jpg", {"version": cutout_poses.POSE_METHOD_VERSION, "camera": {}})
    cache.flush()
    data = json.loads(path.read_text())
    assert data["provenance"]["step"] == cutout_poses.POSE_CACHE_STEP
    assert set(cutout_poses._PoseCache(path, small["root"]).entries) == {"database/cutouts/x.jpg"}
    for mine in ('{"version": 1, "datasets": {}}', "not json", '{"provenance": {"step": "evaluate"}}'):
        path.write_text(mine)
        with pytest.raises(ProvenanceError) as e:
            inloc_mod.InLocDataset(small["root"], cache_dir=tmp_path)
        assert str(path) in _one_line(e) and "never overwritten" in str(e.value)
        assert path.read_text() == mine
    path.write_text(json.dumps({**data, "version": -1}))
    assert cutout_poses._PoseCache(path, small["root"]).entries == {}


@pytest.mark.slow
def test_train_run_folder_of_another_conf_refused_unless_overwrite(tiny_dataset_of, tmp_path, one_torch_thread):
    """A training run resumed (or started over) with another conf is refused in one line naming the folder and the
    key; overwrite starts it over; a folder with checkpoints and no record of ours is never touched."""
    from hloc_rendernet import train as T
    from test_train import _conf
    ds = tiny_dataset_of(0)
    run = tmp_path / "run"
    T.main(_conf(ds, max_steps=1), run)
    other = _conf(ds, lr=1e-3)
    for resume in (True, False):
        with pytest.raises(ProvenanceError) as e:
            T.main(other, run, resume=resume)
        assert str(run) in _one_line(e) and "conf.train.lr was 0.0001, now 0.001" in str(e.value)
        assert "--overwrite" in str(e.value)
    last = T.main(other, run, resume=True, overwrite=True)  # started over: 2 steps of the new conf, none resumed
    assert torch_step(last) == 2 and provenance.read_record(run / T.RUN_CONF)["conf"]["train"]["lr"] == 1e-3
    user = tmp_path / "user"
    (user / "pretrain").mkdir(parents=True)
    (user / "pretrain" / T.CHECKPOINT).write_bytes(b"mine")
    with pytest.raises(ProvenanceError, match="no train_conf.yaml with an hloc_rendernet provenance record"):
        T.main(other, user, overwrite=True)
    assert (user / "pretrain" / T.CHECKPOINT).read_bytes() == b"mine" and not (user / T.RUN_CONF).exists()


def torch_step(path) -> int:
    import torch
    return int(torch.load(path, weights_only=True)["step"])


def test_bench_reports_refuse_a_file_not_theirs(tmp_path):
    """A bench's --json: refused before any work when the file is a user's or another tool's report; its own
    report is rewritten."""
    from bench import bench_train
    user = tmp_path / "mine.json"
    user.write_text('{"mine": 1}')
    with pytest.raises(ProvenanceError) as e:
        bench_train.main(steps=0, json_path=user)  # refused at once: no conf is read, no step timed
    assert str(user) in _one_line(e) and user.read_text() == '{"mine": 1}'
    ours = tmp_path / "bench.json"
    rec = provenance.report_record(ours, "bench_train")
    provenance.write_text(ours, "{}", rec)
    assert provenance.report_record(ours, "bench_train") == rec  # rewritten on the next run
    with pytest.raises(ProvenanceError, match="written by hloc_rendernet's bench_train, not by bench_localization"):
        provenance.report_record(ours, "bench_localization")
