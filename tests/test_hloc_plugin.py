"""hloc_plugin's registration into an installed hloc, and both backends (backends.py) agreeing on the `tiny` preset.

The tests that need hloc skip, saying why, where it is not installed (it is on no package registry);
the error raised without hloc is tested everywhere.
"""

import inspect
import json
import logging
import sys
import types
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
import torch

from hloc_rendernet import backends, hloc_localize, hloc_plugin, io, localize
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.geometry import pose_error

HLOC_REASON = ("hloc is not installed (it is on no package registry: pip install it from "
               "https://github.com/cvg/Hierarchical-Localization to run the agreement tests)")


@pytest.fixture
def no_hloc(monkeypatch):
    """hloc made unimportable for the test (its cached modules hidden, restored afterwards)."""
    for name in [n for n in sys.modules if n == "hloc" or n.startswith("hloc.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "hloc", None)


def fake_hloc(monkeypatch, version, **submodules):
    """A fake hloc package of that version with the given submodules ({name: {attribute: value}})."""
    for name in [n for n in sys.modules if n == "hloc" or n.startswith("hloc.")]:
        monkeypatch.delitem(sys.modules, name)
    for name, attrs in {"": {"__version__": version, "__file__": "/somewhere/hloc/__init__.py", "__path__": []},
                        **submodules}.items():
        module = types.ModuleType("hloc" + name)
        module.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, "hloc" + name, module)


# ----------------------------------------------------------------------------- everywhere

def test_clear_error_without_hloc(no_hloc):
    with pytest.raises(ImportError, match="hloc is not installed.*Hierarchical-Localization.*backend='own'"):
        hloc_plugin.register()
    with pytest.raises(ImportError, match="hloc is not installed"):
        backends.get_steps("hloc")
    assert not hloc_plugin.hloc_available()
    assert backends.resolve_backend("auto") == "own"
    assert backends.get_steps("auto").backend == "own"
    with pytest.raises(ValueError, match="Unknown backend"):
        backends.get_steps("colmap")


def test_clear_error_with_too_old_hloc(monkeypatch):
    fake_hloc(monkeypatch, "1.3")
    with pytest.raises(hloc_plugin.HlocVersionError, match=r"hloc 1.3 .* too old: .*>= 1.5"):
        hloc_plugin.register()
    # the right version but not what the plugin uses (a fork, a broken install)
    fake_hloc(monkeypatch, "1.5", **{".extract_features": {"main": None},
                                     ".match_features": {"main": None, "confs": {}}, ".utils": {"__path__": []},
                                     ".utils.base_model": {"BaseModel": object}})
    with pytest.raises(hloc_plugin.HlocVersionError,
                       match=r"hloc 1.5 .* lacks hloc.extract_features.confs, hloc.pairs_from_retrieval, "
                             r"hloc.localize_inloc, hloc.utils.base_model.dynamic_load, hloc.extractors"):
        hloc_plugin.register()
    assert backends.get_steps("auto").backend == "own"


def test_both_backends_have_the_same_signatures():
    for step in ("extract_local", "extract_global", "pairs", "match", "localize"):
        own, hloc = getattr(backends, f"_own_{step}"), getattr(backends, f"_hloc_{step}")
        assert inspect.signature(own) == inspect.signature(hloc), step


def test_confs_name_our_wrapped_models():
    confs = hloc_plugin.our_confs()
    assert set(confs["extract_features"]) >= {"xfeat", "xfeat-dense", "vlad", "gem"}
    assert set(confs["match_features"]) >= {"NN-mutual", "NN-ratio", "lighterglue"}
    for step in confs.values():
        for name, conf in step.items():
            assert conf["model"]["name"].startswith("rendernet_"), name
    vlad = hloc_plugin.hloc_global_conf({"output": "g", "model": {"name": "vlad"}},
                                        local_conf={"model": {"name": "xfeat", "max_keypoints": 7},
                                                    "preprocessing": {"resize_max": 320}}, model_path="m.npz")
    assert vlad["model"] == {"name": "rendernet_vlad", "model_path": "m.npz",
                             "local": {"name": "xfeat", "max_keypoints": 7}, "half_inputs": True}
    # the local model of the conf, ours (a registered hloc name translated back), is the one VLAD sees
    registered = hloc_plugin.hloc_local_conf({"model": {"name": "superpoint_standin"}, "preprocessing": {}})
    assert registered["model"]["name"] == "rendernet_superpoint_standin"
    standin = hloc_plugin.hloc_global_conf({"output": "g", "model": {"name": "vlad"}}, local_conf=registered,
                                           model_path="m.npz")
    assert standin["model"]["local"] == {"name": "superpoint_standin"}
    assert vlad["preprocessing"] == {"resize_max": 320}  # VLAD sees what the local features saw
    with pytest.raises(ValueError, match="needs model_path.*fit_global"):
        hloc_plugin.OfflineGlobal({"kind": "vlad"})


# ----------------------------------------------------------------------------- with hloc

@pytest.fixture(scope="module")
def hloc():
    return pytest.importorskip("hloc", reason=HLOC_REASON)


def test_register_is_idempotent_and_never_shadows_hloc(hloc, monkeypatch):
    from hloc import extract_features as h_extract, extractors, match_features as h_match, matchers
    from hloc.utils.base_model import BaseModel, dynamic_load

    stock_nn = dict(h_match.confs["NN-mutual"])
    where = hloc_plugin.register()
    sizes = len(h_extract.confs), len(h_match.confs)
    assert hloc_plugin.register() == where and (len(h_extract.confs), len(h_match.confs)) == sizes
    assert where["extract_features"] == {**{n: n for n in ("xfeat", "xfeat-dense", "vlad", "gem")},
                                         "aliked-n16": "rendernet-aliked-n16"}  # hloc has its own aliked-n16
    assert where["match_features"] == {"NN-mutual": "rendernet-NN-mutual", "NN-ratio": "rendernet-NN-ratio",
                                       "lighterglue": "lighterglue", "aliked+lightglue": "rendernet-aliked+lightglue"}
    assert h_match.confs["NN-mutual"] == stock_nn  # hloc's own conf kept
    for root, name in ((extractors, "rendernet_xfeat"), (extractors, "rendernet_vlad"),
                       (matchers, "rendernet_nearest_neighbor"), (matchers, "rendernet_lighterglue")):
        assert issubclass(dynamic_load(root, name), BaseModel)
    assert dynamic_load(matchers, "nearest_neighbor").__module__ == "hloc.matchers.nearest_neighbor"
    # a conf of hloc that happens to have one of our names is kept; ours goes to the prefixed name
    monkeypatch.setattr(h_extract, "confs", {**h_extract.confs, "xfeat": {"output": "theirs", "model": {}}})
    assert hloc_plugin.register()["extract_features"]["xfeat"] == "rendernet-xfeat"
    assert h_extract.confs["xfeat"]["output"] == "theirs"


@pytest.fixture(scope="module")
def runs(hloc, tiny_baseline_of):
    """The baseline pipeline on both backends (the session's runs on the tiny dataset, conftest; read only):
    {backend: outputs dir}."""
    return {backend: tiny_baseline_of(backend)[0] for backend in ("own", "hloc")}


def h5_datasets(path):
    out = {}
    with h5py.File(path, "r") as fd:
        fd.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


def the(outputs, pattern):
    (path,) = outputs.glob(pattern)
    return path


def test_same_local_features(runs):
    own, hl = (h5_datasets(the(runs[b], "feats-*.h5")) for b in ("own", "hloc"))
    assert set(own) == set(hl) and len(own) > 0
    for key, value in own.items():
        assert hl[key].dtype == value.dtype and hl[key].shape == value.shape, key
        np.testing.assert_allclose(hl[key].astype(np.float64), value.astype(np.float64), rtol=1e-3, atol=1e-3,
                                   err_msg=key)


def test_registered_conf_through_hlocs_own_main(runs, tiny, tmp_path):
    """hloc's extract_features.main(extract_features.confs['xfeat'], ...) unchanged, after register()."""
    from hloc import extract_features as h_extract
    hloc_plugin.register()
    names = InLocDataset(tiny).database_names()[:3]  # 160 x 120 cutouts: no resize with either conf
    path = h_extract.main(h_extract.confs["xfeat"], tiny, tmp_path, image_list=names)
    ours = h5_datasets(the(runs["own"], "feats-*.h5"))
    for key, value in h5_datasets(path).items():
        np.testing.assert_allclose(value.astype(np.float64), ours[key].astype(np.float64), atol=1e-3, err_msg=key)


def test_same_global_descriptors_and_pairs(runs, tmp_path):
    own, hl = (the(runs[b], "global-feats-*.h5") for b in ("own", "hloc"))
    names = io.list_h5_names(own)
    assert names == io.list_h5_names(hl)
    np.testing.assert_allclose(io.read_global(hl, names).astype(np.float64),
                               io.read_global(own, names).astype(np.float64), atol=2e-3)
    assert the(runs["own"], "*-model.npz").name == the(runs["hloc"], "*-model.npz").name
    # same pairs for the same descriptors (and so in the two pipelines, whose descriptors are the same)
    queries = [n for n in names if n.startswith("query/")]
    db = [n for n in names if not n.startswith("query/")]
    for backend in ("own", "hloc"):
        backends.get_steps(backend).pairs_from_retrieval(own, tmp_path / f"{backend}.txt", 10, query_list=queries,
                                                         db_list=db)
    assert io.parse_pairs(tmp_path / "own.txt") == io.parse_pairs(tmp_path / "hloc.txt")
    assert io.parse_pairs(the(runs["own"], "pairs-*.txt")) == io.parse_pairs(the(runs["hloc"], "pairs-*.txt"))


def matches0(path):
    return {k.rsplit("/", 1)[0]: v for k, v in h5_datasets(path).items() if k.endswith("/matches0")}


def test_same_matches_for_the_same_matcher(runs, tmp_path):
    from hloc.matchers.nearest_neighbor import NearestNeighbor as HlocNN
    features, pairs = the(runs["own"], "feats-*.h5"), the(runs["own"], "pairs-*.txt")
    ours = matches0(the(runs["own"], "matches-*.h5"))
    # our mutual NN run by hloc's match_features (the hloc pipeline's matches): the same matches
    got = matches0(the(runs["hloc"], "matches-*.h5"))
    assert got.keys() == ours.keys() and all(np.array_equal(got[k], ours[k]) for k in ours)
    # hloc's own NN-mutual: nearly the same ...
    stock = matches0(backends.get_steps("hloc").match("hloc:NN-mutual", pairs, features,
                                                      matches=tmp_path / "stock.h5"))
    assert stock.keys() == ours.keys()
    same = sum(int((stock[k] == ours[k]).sum()) for k in ours) / sum(len(v) for v in ours.values())
    assert same > 0.99, same
    # ... and the difference is only that it does not re-normalise the float16 descriptors
    model = HlocNN({"do_mutual_check": True})
    for q, r in io.parse_pairs(pairs)[:10]:
        d = [torch.nn.functional.normalize(torch.from_numpy(io.read_features(features, n)["descriptors"]).float(),
                                           dim=0)[None] for n in (q, r)]
        m = model({"descriptors0": d[0], "descriptors1": d[1]})["matches0"][0].numpy()
        assert np.array_equal(m, ours[io.names_to_pair(q, r)])
    # LighterGlue, registered under its own name in hloc's confs
    subset = tmp_path / "pairs-lg.txt"
    io.write_pairs(subset, io.parse_pairs(pairs)[:6])
    lg = {b: matches0(backends.get_steps(b).match("lighterglue", subset, features, matches=tmp_path / f"lg-{b}.h5"))
          for b in ("own", "hloc")}
    assert lg["own"].keys() == lg["hloc"].keys() and all(np.array_equal(lg["own"][k], lg["hloc"][k]) for k in lg["own"])


class _Proxy(types.ModuleType):
    """pycolmap with some attributes replaced (for one module under test)."""

    def __init__(self, **overrides):
        super().__init__("pycolmap_proxy")
        self.__dict__.update(overrides)

    def __getattr__(self, name):
        return getattr(pycolmap, name)


def test_poses_agree_with_localize_inloc(runs, tiny, tmp_path, monkeypatch):
    """Our localize (the own pipeline's poses) vs hloc's localize_inloc on the same files.

    localize_inloc leaves pycolmap's RANSAC unseeded, and on `tiny` its poses vary between runs by
    metres (11 to 100 inliers of 300 to 600 correspondences); the hloc backend seeds it as ours. Then
    the one difference left is the half pixel added to the keypoints (COLMAP's convention, which
    localize_inloc skips): without it, the poses are localize_inloc's; with it, they agree to 1 cm and
    0.1 degree wherever RANSAC keeps the same inliers. Where the 0.5 px shift changes RANSAC's consensus
    (a query whose pose the matches barely determine), they differ by what that query's few inliers allow.
    """
    from hloc import localize_inloc
    d = runs["own"]
    files = (the(d, "pairs-*.txt"), the(d, "feats-*.h5"), the(d, "matches-*.h5"))
    dataset = InLocDataset(tiny, cache_dir=d)
    hl = backends.get_steps("hloc").localize_baseline(tiny, *files, tmp_path / "hloc.txt", dataset=dataset)
    assert (tmp_path / "hloc.txt_logs.pkl").exists()  # localize_inloc's run, not the fallback
    assert localize_inloc.pycolmap is pycolmap  # the seed was given for the call only
    hloc_logs = json.loads((tmp_path / "hloc.txt_logs.json").read_text())["loc"]
    ours = io.read_poses(the(d, "*_baseline.txt"))
    our_logs = json.loads(the(d, "*_baseline.txt_logs.json").read_text())["loc"]
    theirs = io.read_poses(hl)
    assert io.read_poses(the(runs["hloc"], "*_baseline.txt")).keys() == theirs.keys()

    def inliers_per_view(log):
        return [v.get("inliers", 0) for v in log["retrieved"]]

    same_consensus = [q for q in our_logs if our_logs[q]["success"]
                      and inliers_per_view(our_logs[q]) == inliers_per_view(hloc_logs[q])]
    assert same_consensus, "no query kept the same inliers on both"
    for q in same_consensus:
        dt, dr = pose_error(ours[q.split("/")[-1]], theirs[q.split("/")[-1]])
        assert dt < 0.01 and dr < 0.1, (q, dt, dr)
    # without the half pixel, every pose is localize_inloc's
    real = pycolmap.estimate_and_refine_absolute_pose
    monkeypatch.setattr(localize, "pycolmap", _Proxy(
        estimate_and_refine_absolute_pose=lambda p2d, *a, **k: real(np.ascontiguousarray(p2d - 0.5), *a, **k)))
    no_half = io.read_poses(localize.main(tiny, *files, tmp_path / "nohalf.txt", dataset=dataset))
    assert no_half.keys() == theirs.keys()
    for name in theirs:
        dt, dr = pose_error(no_half[name], theirs[name])
        assert dt < 1e-3 and dr < 1e-2, (name, dt, dr)
    print(f"\n{len(same_consensus)}/{len(our_logs)} queries with the same RANSAC inliers on both (within 1 cm, "
          "0.1 deg); all the same pose without the half pixel")


def test_hloc_localize_reuses_its_files_and_the_fallbacks(runs, tiny, tmp_path, monkeypatch, caplog):
    """A rerun on the same conf and inputs rewrites nothing: localize_inloc's files, and our localize's where an
    earlier run fell back to it."""
    d = runs["own"]
    files = (the(d, "pairs-*.txt"), the(d, "feats-*.h5"), the(d, "matches-*.h5"))
    dataset = InLocDataset(tiny, cache_dir=d)
    step = backends.get_steps("hloc").localize_baseline

    def stamps(results):
        return [p.stat().st_mtime_ns for p in (results, Path(f"{results}_logs.json"))]

    log = logging.getLogger("hloc_rendernet")  # propagate is off: hand caplog's handler to it
    log.addHandler(caplog.handler)
    monkeypatch.setattr(log, "handlers", log.handlers)  # restored after the test (the handler removed with it)

    stock = step(tiny, *files, tmp_path / "stock.txt", dataset=dataset)
    assert (tmp_path / "stock.txt_logs.pkl").exists()
    before = stamps(stock)
    caplog.clear()
    assert step(tiny, *files, stock, dataset=dataset) == stock and stamps(stock) == before
    assert "Reusing" in caplog.text
    monkeypatch.setattr(hloc_localize, "_inloc_camera_mismatch", lambda dataset, queries: "a test's camera")
    fallback = step(tiny, *files, tmp_path / "fallback.txt", dataset=dataset)
    assert not (tmp_path / "fallback.txt_logs.pkl").exists()
    assert json.loads(Path(f"{fallback}_logs.json").read_text()).get("backend") != "hloc.localize_inloc"
    before = stamps(fallback)
    caplog.clear()
    assert step(tiny, *files, fallback, dataset=dataset) == fallback and stamps(fallback) == before
    assert "Reusing" in caplog.text


def test_hloc_pipeline_used_localize_inloc(runs):
    logs = json.loads(the(runs["hloc"], "*_baseline.txt_logs.json").read_text())
    assert logs["backend"] == "hloc.localize_inloc"
    assert the(runs["hloc"], "*_baseline.txt_logs.pkl").exists()
    assert json.loads(the(runs["hloc"], "eval.json").read_text())["Baseline"]["all"]
