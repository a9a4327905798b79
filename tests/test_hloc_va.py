"""RenderNet's steps in an hloc script (hloc_va): the whitened retrieval file, the conf checks, and, with hloc
installed, the script of hloc's own calls plus ours on the tiny preset against pipelines.rendernet's rows, with
XFeat and with the SuperPoint stand-in."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from hloc_rendernet import extract_features, filenames, hloc_plugin, hloc_va, io, pairs_from_retrieval, provenance
from hloc_rendernet.hloc_va import TEACHER_GLOBAL
from hloc_rendernet.datasets.inloc import parse_cutout_name
from hloc_rendernet.geometry import pose_error
from hloc_rendernet.rendernet import RenderNet, save_checkpoint
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from pipelines import hloc_script
from pipelines import rendernet as pipeline

from conftest import TruePoses
from test_aliked import NEEDS as NEEDS_ALIKED
from test_build_virtual_db import TEACHERS
from test_hloc_plugin import HLOC_REASON

PV, VA, PR = "Baseline (per-view hypotheses)", "VA (RenderNet)", "VA + PR (full RenderNet)"
FEW_VIEWS = {"directions": ["front"], "yaws": [0, 120, 240], "floors": {}}  # a few virtual views a scan
NUM_RETRIEVED, RESIZE_MAX, RENDER_MAX = 10, 320, 160


class LevelCutouts(TruePoses):
    """The level cutouts only, with the generator's exact poses: the steps in seconds, not minutes."""

    def database_names(self, floors=None):
        return [n for n in super().database_names(floors) if parse_cutout_name(n).pitch == 0]


def _global_file(path, names, dim=16, seed=0):
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as fd:
        for n in names:
            io.write_group(fd, n, {"global_descriptor": rng.standard_normal(dim).astype(np.float32)})
    return path


def test_retrieval_descriptors_rank_as_the_whitened_retrieval(tmp_path):
    db = [f"db/{i:03d}.jpg" for i in range(30)] + [f"virtual/DUC1/{i:03d}.jpg" for i in range(20)]
    queries = [f"query/{i:02d}.jpg" for i in range(6)]
    glob = _global_file(tmp_path / "global.h5", db + queries)
    vdb = {"global_features": glob, "db_names": db}
    out = hloc_va.retrieval_descriptors(vdb, queries, num_matched=5)
    ours = pairs_from_retrieval.main(glob, tmp_path / "ours.txt", 5, query_list=queries, db_list=db, whiten=True)
    with h5py.File(out, "r") as fd:
        q = np.stack([fd[n]["global_descriptor"][()] for n in queries])
        d = np.stack([fd[n]["global_descriptor"][()] for n in db])
        assert fd[db[0]]["global_descriptor"].dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-6)
    top = torch.from_numpy(q @ d.T).topk(5, dim=1).indices.numpy()  # hloc's product and topk, no min_score here
    assert io.parse_pairs(ours) == [(queries[i], db[j]) for i in range(len(queries)) for j in top[i]]
    # reused under the same record; other names: refused unless overwrite, which rewrites it
    stamp = out.stat().st_mtime_ns
    assert hloc_va.retrieval_descriptors(vdb, queries) == out and out.stat().st_mtime_ns == stamp
    with pytest.raises(Exception, match="overwrite"):
        hloc_va.retrieval_descriptors({**vdb, "db_names": db[:-1]}, queries)


def test_conf_checks_teacher_checkpoint_and_keys(tmp_path, env):
    net = RenderNet({"descriptor_dim": 256, "global_dim": env["gmodel"].dim})
    standin = save_checkpoint(tmp_path / "standin.pt", net, {"model": net.conf},
                              {**TEACHERS, "local": "superpoint_standin"})
    with pytest.raises(ValueError, match=r"Teacher mismatch.*superpoint_standin.*'xfeat'"):
        hloc_va.check_conf({**hloc_va.confs["rendernet"], "checkpoint": standin})
    assert hloc_va.check_conf({**hloc_va.confs["rendernet"], "teacher": "superpoint_standin",
                               "checkpoint": standin})["mode"] == "rendernet"
    with pytest.raises(ValueError, match="unknown local teacher 'sift'"):
        hloc_va.check_conf({**hloc_va.confs["rendernet"], "teacher": "sift", "checkpoint": standin})
    with pytest.raises(ValueError, match="needs a RenderNet checkpoint"):
        hloc_va.check_conf(hloc_va.confs["rendernet"])
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        hloc_va.check_conf({**hloc_va.confs["rendernet"], "checkpoint": tmp_path / "nope.pt"})
    with pytest.raises(ValueError, match="unknown conf keys.*chekpoint"):
        hloc_va.check_conf({**hloc_va.confs["rendernet"], "chekpoint": standin})
    assert hloc_va.check_conf(hloc_va.confs["rendernet-projected"])["checkpoint"] is None  # w/o local needs none
    # the pipeline's VA rows and the hloc confs are the same rows
    assert dict(pipeline.ROWS[VA].build) == hloc_va.confs["rendernet"]["build"]
    assert pipeline.localization_conf(VA) == {**pipeline.localize.confs["inloc"],
                                              **hloc_va.confs["rendernet"]["localize"]}


def test_build_refuses_missing_files_and_model(tmp_path, env):
    conf = {**hloc_va.confs["rendernet-projected"]}
    with pytest.raises(FileNotFoundError, match="features file .*nope.h5 not found"):
        hloc_va.build_virtual_db(conf, env["dataset"], tmp_path / "nope.h5", env["clean"] / "global-feats.h5",
                                 tmp_path)
    glob = tmp_path / "g" / "global-feats.h5"
    glob.parent.mkdir()
    glob.write_bytes((env["clean"] / "global-feats.h5").read_bytes())
    with pytest.raises(FileNotFoundError, match="fitted global model .*fit_global"):
        hloc_va.build_virtual_db(conf, env["dataset"], env["clean"] / "feats.h5", glob, tmp_path)
    with pytest.raises(ValueError, match=r"superpoint_inloc.*256-d.*holds 64-d"):  # XFeat's features, SuperPoint's conf
        hloc_va.build_virtual_db({**conf, "teacher": "superpoint_inloc"}, env["dataset"], env["clean"] / "feats.h5",
                                 env["clean"] / "global-feats.h5", tmp_path)
    assert not (tmp_path / conf["output"]).exists()  # nothing written before the checks


def _without_record(src, dst):
    """A copy of one of our HDF5 files as hloc would have written it: no provenance record."""
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as fd:
        del fd.attrs[provenance.H5_ATTR]
    assert provenance.read_record(dst) is None
    return dst


def test_build_into_copies_of_files_without_our_record(tmp_path, env):
    """hloc's files (no record of ours) are copied, never written; a rerun reuses the copies while the originals are
    unchanged, and refuses them, naming the file, once an original changed."""
    hl = tmp_path / "hloc"
    hl.mkdir()
    feats = _without_record(env["clean"] / "feats.h5", hl / "feats.h5")
    glob = _without_record(env["clean"] / "global-feats.h5", hl / "global-feats.h5")
    shutil.copy(env["clean"] / "global-feats-model.npz", hl / "global-feats-model.npz")
    conf = {**hloc_va.confs["rendernet-projected"], "build": {**TEACHER_GLOBAL, "validate": False}}
    before = {p: p.read_bytes() for p in (feats, glob)}
    vdb = hloc_va.build_virtual_db(conf, env["dataset"], feats, glob, tmp_path, views=env["views"][:2])
    assert all(p.read_bytes() == b for p, b in before.items())  # hloc's own files untouched
    assert len(vdb["virtual_names"]) == 2 and vdb["db_names"][-2:] == vdb["virtual_names"]
    with h5py.File(vdb["features"], "r") as fd:
        assert {"keypoints", "descriptors", "scores", "image_size"} <= set(fd[vdb["virtual_names"][0]])
    assert provenance.read_record(vdb["features"])["inputs"]["file"].startswith("sha256:")
    again = hloc_va.build_virtual_db(conf, env["dataset"], feats, glob, tmp_path, views=env["views"][:2])
    assert again["features"] == vdb["features"]
    with h5py.File(feats, "a") as fd:  # hloc's extract_features adds an image to the original
        fd.create_group("another/image.jpg").create_dataset("keypoints", data=np.zeros((1, 2), np.float32))
    with pytest.raises(provenance.ProvenanceError, match=r"feats.h5 is not a copy of .*feats.h5 any more"):
        hloc_va.build_virtual_db(conf, env["dataset"], feats, glob, tmp_path, views=env["views"][:2])


# ----------------------------------------------------------------------------- with hloc

def _agree(results_a, results_b, max_dt=0.01, max_dr=0.1):
    """(queries within max_dt m / max_dr deg of each other, queries in both): the plugin tests' bound."""
    a, b = io.read_poses(results_a), io.read_poses(results_b)
    close = [q for q in a if q in b and all(np.less_equal(pose_error(a[q], b[q]), (max_dt, max_dr)))]
    return len(close), len(set(a) & set(b)), len(a), len(b)


@pytest.mark.slow
def test_hloc_script_gives_the_pipelines_rows(tiny, tmp_path, monkeypatch):
    """pipelines.hloc_script (hloc's calls + hloc_va's) against pipelines.rendernet's rows on the same dataset."""
    pytest.importorskip("hloc", reason=HLOC_REASON)
    monkeypatch.setitem(extract_features.DEFAULT_PREPROCESSING, "reduced_decode", False)  # hloc decodes exactly
    dataset = LevelCutouts(tiny, cache_dir=tmp_path / "pipeline")
    files = pipeline.database_files(dataset, tmp_path / "pipeline", num_retrieved=NUM_RETRIEVED,
                                    resize_max=RESIZE_MAX)
    torch.manual_seed(0)
    net = RenderNet({"descriptor_dim": 64, "global_dim": GlobalModel.load(files["global_model"]).dim})
    ckpt = save_checkpoint(tmp_path / "rn.pt", net, {"model": net.conf}, TEACHERS)
    rows = {row: pipeline.localize_row(dataset, files, tmp_path / "pipeline", row, {"finetune": ckpt},
                                       tmp_path / "pipeline" / f"{pipeline.row_slug(row)}.txt",
                                       virtual_conf=FEW_VIEWS, refine_conf={"render_max_size": RENDER_MAX})
            for row in (PV, VA, PR)}
    # the same rows through hloc's own calls
    root = tmp_path / "hloc"
    va_conf = {"virtual_views": FEW_VIEWS, "refine": {"render_max_size": RENDER_MAX}}
    results = hloc_script.main(tiny, root, ckpt, num_retrieved=NUM_RETRIEVED, resize_max=RESIZE_MAX,
                               va_conf=va_conf, dataset_obj=LevelCutouts(tiny, cache_dir=root))
    ours_pairs = filenames.pairs(pipeline.row_dir(tmp_path / "pipeline", VA), "vlad", NUM_RETRIEVED, "va")
    va_pairs = root / f"pairs-query-va-vlad{NUM_RETRIEVED}.txt"
    assert io.parse_pairs(va_pairs) == io.parse_pairs(ours_pairs)  # hloc's retrieval ranks as ours
    assert any(r.startswith("virtual/") for _, r in io.parse_pairs(va_pairs))
    for row in (PV, VA, PR):
        close, common, n_hloc, n_ours = _agree(results[row], rows[row])
        assert n_hloc == n_ours == common and close >= common - 1, (row, close, common)
    assert io.read_poses(results["Baseline"])  # hloc's localize_inloc
    logs = json.loads(filenames.logs(results[PR]).read_text())
    assert logs["refinement"]["matcher"]["model"]["name"] == "rendernet_nearest_neighbor"  # through hloc's interface
    assert any(log.get("refinement") for log in logs["loc"].values())
    assert set(json.loads((root / "eval.json").read_text())) >= {"thresholds", "Baseline", VA, PR}


ALIKED_TEACHER = pytest.param(
    "aliked-n16", {"name": "aliked", "model_name": "aliked-n16", "max_keypoints": 512, "detection_threshold": 0.005},
    "rendernet-aliked+lightglue", 128, "aliked_lightglue",
    marks=NEEDS_ALIKED, id="aliked")  # the tiny cutouts have about 12 ALIKED keypoints above its default 0.2


@pytest.mark.slow
@pytest.mark.parametrize("teacher, model, matcher, dim, matcher_model", [
    pytest.param("superpoint_standin", {"name": "superpoint_standin", "max_keypoints": 512}, "NN-mutual", 256,
                 "nearest_neighbor", id="standin"), ALIKED_TEACHER])
def test_hloc_script_runs_with_another_teacher(tiny, tmp_path, monkeypatch, teacher, model, matcher, dim,
                                               matcher_model):
    """The SuperPoint stand-in with hloc's own mutual NN, ALIKED-n16 with its LightGlue (registered in hloc's
    matcher table), in matching and in PR."""
    pytest.importorskip("hloc", reason=HLOC_REASON)
    from hloc_rendernet import train as T
    monkeypatch.setitem(extract_features.DEFAULT_PREPROCESSING, "reduced_decode", False)
    tconf = {"data": {"scannet_dir": str(tiny / "scannet"), "image_size": [160, 120], "val_split": "frames",
                      "num_sources": 3},
             "teachers": {"local": model},
             "train": {"epochs": 1, "pairs_per_epoch": 4, "batch_size": 2, "val_pairs": 2, "progress": False}}
    ckpt = T.main(tconf, tmp_path / "train")
    root = tmp_path / "hloc"
    dataset = LevelCutouts(tiny, cache_dir=root)
    local_conf = hloc_plugin.hloc_local_conf({"output": "feats-teacher", "model": model,
                                              "preprocessing": {"grayscale": False}})
    va_conf = {"virtual_views": FEW_VIEWS, "refine": {"render_max_size": RENDER_MAX}}
    vlad = {"output": "global-feats-teacher-vlad", "model": {"name": "vlad", "num_words": 8, "kmeans_iters": 5,
                                                              "pca_dim": 32}}
    with pytest.raises(ValueError, match="Teacher mismatch"):  # the checkpoint is not XFeat's
        hloc_script.main(tiny, root, ckpt, local=local_conf, matcher=matcher, num_retrieved=NUM_RETRIEVED,
                         resize_max=RESIZE_MAX, va_conf=va_conf, global_=vlad, dataset_obj=dataset)
    # the same call with the right teacher goes on from the baseline's files
    results = hloc_script.main(tiny, root, ckpt, teacher=teacher, local=local_conf, matcher=matcher,
                               num_retrieved=NUM_RETRIEVED, resize_max=RESIZE_MAX, va_conf=va_conf, global_=vlad,
                               dataset_obj=dataset)
    assert any(r.startswith("virtual/") for _, r in io.parse_pairs(root / f"pairs-query-va-vlad{NUM_RETRIEVED}.txt"))
    with h5py.File(root / "virtual-rendernet" / "feats-teacher-r320.h5", "r") as fd:
        virtual = [n for n in io.list_h5_names(root / "virtual-rendernet" / "virtual-geometry.h5")]
        assert fd[virtual[0]]["descriptors"].shape[0] == dim
    logs = json.loads(filenames.logs(results[PR]).read_text())
    assert logs["refinement"]["matcher"]["model"]["name"].endswith(matcher_model)
    assert any(log.get("num_virtual_inliers", 0) > 0 for log in logs["loc"].values())
    assert all(io.read_poses(path) for path in results.values())


def test_check_matched_names_the_queries_localize_inloc_cannot_localize(tmp_path):
    """A query none of whose retrieved views has skip_matches matches is named before hloc's localize_inloc would
    stop on numpy's error; a pair missing from the matches file names both files; nothing is written."""
    pairs = tmp_path / "pairs.txt"
    io.write_pairs(pairs, [("q1.jpg", "a.jpg"), ("q1.jpg", "b.jpg"), ("q2.jpg", "a.jpg")])
    matches = tmp_path / "matches.h5"
    with h5py.File(matches, "w") as fd:
        for (q, r), n in ((("q1.jpg", "a.jpg"), 3), (("q1.jpg", "b.jpg"), 12), (("q2.jpg", "a.jpg"), 4)):
            m = np.full(20, -1, np.int32)
            m[:n] = np.arange(n)
            fd.create_group(io.names_to_pair(q, r)).create_dataset("matches0", data=m)
    assert hloc_va.check_matched(pairs, matches, skip_matches=4) == {"q1.jpg": 12, "q2.jpg": 4}
    with pytest.raises(ValueError, match=r"1 of 2 queries .* q2\.jpg: at most 4\).*skip_matches"):
        hloc_va.check_matched(pairs, matches, skip_matches=10)
    io.write_pairs(pairs, [("q1.jpg", "c.jpg")])
    with pytest.raises(KeyError, match=r"\(q1\.jpg, c\.jpg\) of .*pairs\.txt is not in matches file .*matches\.h5"):
        hloc_va.check_matched(pairs, matches)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["matches.h5", "pairs.txt"]
