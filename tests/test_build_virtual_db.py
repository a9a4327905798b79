"""Virtual database builder on the `tiny` preset: hloc-valid groups, geometry, resuming, modes, errors."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from hloc_rendernet import build_virtual_db as B
from hloc_rendernet import extract_features, extract_global, io, match_features, virtual_sources
from hloc_rendernet import virtual_views as V
from hloc_rendernet.datasets.inloc import parse_cutout_name
from hloc_rendernet.geometry import camera_matrix
from hloc_rendernet.render import render
from hloc_rendernet.render_image_net import RenderImageNet
from hloc_rendernet.rendernet import RenderNet, load_model, network_inputs, save_checkpoint
from hloc_rendernet.teachers.global_descriptors import GlobalModel

from conftest import TruePoses

TEACHERS = {"local": "xfeat", "global": "vlad"}


def _checkpoint(path, global_dim, teachers=TEACHERS, **conf):
    torch.manual_seed(0)
    net = RenderNet({"descriptor_dim": 64, "global_dim": global_dim, **conf})
    return save_checkpoint(path, net, {"model": net.conf}, teachers)


def build_env(root, ds_dir) -> dict:
    """The shared fixture ``env`` (conftest, once a session): DUC1's level cutouts of the tiny dataset ds_dir with
    clean features and a VLAD model in root/clean, an untrained checkpoint, a few valid virtual views."""
    dataset = TruePoses(ds_dir)
    # a small database keeps the fixture fast: the level cutouts of DUC1 (the sources are chosen among them)
    db = [n for n in dataset.database_names(["DUC1"]) if parse_cutout_name(n).pitch == 0]
    query = [q for q in dataset.query_names() if "DUC1" in q][:1]
    clean = root / "clean"
    conf = extract_features.confs["xfeat"]
    feats = extract_features.main(conf, ds_dir, feature_path=clean / "feats.h5", image_list=db)
    # the query at another resize: extracted apart (a features file holds one conf, its provenance record), then
    # its group copied in (a test shortcut: the file's record names the database's conf)
    qfeats = extract_features.main(extract_features.with_resize_max(conf, 320), ds_dir,
                                   feature_path=root / "query-feats.h5", image_list=query)
    with h5py.File(qfeats, "r") as src, h5py.File(feats, "a") as dst:
        parent, base = query[0].rsplit("/", 1)
        src.copy(src[query[0]], dst.require_group(parent), name=base)
    vlad = {"output": "global-feats", "model": {"name": "vlad", "num_words": 16, "kmeans_iters": 10, "pca_dim": 64}}
    extract_global.main(vlad, ds_dir, db_list=db, local_features=feats, global_path=clean / "global-feats.h5")
    gmodel = GlobalModel.load(clean / "global-feats-model.npz")
    ckpt = _checkpoint(root / "ckpt.pt", gmodel.dim)
    views = [v for v in V.sample_poses(dataset, ["DUC1"]) if v["direction"] in ("front", "left")][:24:4]
    kept, _ = V.filter_valid(views, dataset)
    assert len(kept) >= 3, "the tiny preset should give a few valid virtual views"
    return {"root": root, "ds": ds_dir, "dataset": dataset, "clean": clean, "query": query[0], "db": db,
            "gmodel": gmodel, "ckpt": ckpt, "views": kept, "sampled": views}


def _copy_files(env, dst):
    dst.mkdir(parents=True, exist_ok=True)
    for f in env["clean"].iterdir():
        shutil.copy(f, dst / f.name)
    return dst / "feats.h5", dst / "global-feats.h5"


def _build(env, dst, mode="rendernet", views=None, ckpt=None, **kw):
    feats, glob = (dst / "feats.h5", dst / "global-feats.h5") if (dst / "feats.h5").exists() else _copy_files(env, dst)
    geo = B.main(None, feats, glob, ckpt or env["ckpt"], dst / "out", mode=mode, dataset=env["dataset"],
                 views=views if views is not None else env["views"], **kw)
    return feats, glob, geo


@pytest.fixture(scope="module")
def built(env):
    dst = env["root"] / "built"
    feats, glob, geo = _build(env, dst, views=env["sampled"])  # validated inside: only the valid ones are built
    return {"dir": dst, "feats": feats, "glob": glob, "geo": geo}


def test_groups_match_the_real_ones_and_hloc_matching_accepts_them(env, built):
    virt = [n for n in io.list_h5_names(built["feats"]) if n.startswith("virtual/")]
    assert set(virt) == {v["name"] for v in env["views"]}  # only the valid ones of the sampled views
    real = env["db"][0]
    with h5py.File(built["feats"], "r") as fd:
        ref = fd[real]
        for n in virt:
            g = fd[n]
            assert set(g) == set(ref)
            assert {k: g[k].dtype for k in g} == {k: ref[k].dtype for k in ref}
            N = g["keypoints"].shape[0]
            assert N > 10 and g["keypoints"].shape == (N, 2)
            assert g["descriptors"].shape == (64, N) and g["scores"].shape == (N,)
            assert tuple(g["image_size"][()]) == (160, 120)
            assert g["keypoints"].attrs["uncertainty"] == ref["keypoints"].attrs["uncertainty"]
            d = g["descriptors"][()].astype(np.float32)
            assert np.allclose(np.linalg.norm(d, axis=0), 1, atol=1e-2)
    with h5py.File(built["glob"], "r") as fd:
        for n in virt:
            assert fd[n]["global_descriptor"].dtype == fd[real]["global_descriptor"].dtype
            assert fd[n]["global_descriptor"].shape == fd[real]["global_descriptor"].shape
    # hloc-style matching: query <-> virtual, and virtual <-> its first source (which it should match well)
    with h5py.File(built["geo"], "r") as fd:
        first_src = {n: fd[n]["sources"].asstr()[0] for n in virt}
    pairs = built["dir"] / "pairs.txt"
    io.write_pairs(pairs, [(env["query"], n) for n in virt] + [(n, first_src[n]) for n in virt])
    matches = match_features.main(match_features.confs["NN-mutual"], pairs, built["feats"],
                                  matches=built["dir"] / "matches.h5")
    for n in virt:
        m, _ = io.read_matches(matches, env["query"], n)
        assert m.ndim == 2 and m.shape[1] == 2
        m, _ = io.read_matches(matches, n, first_src[n])
        assert len(m) > 10, (n, len(m))


def test_geometry_reprojects_to_the_keypoints(built):
    with h5py.File(built["geo"], "r") as geo, h5py.File(built["feats"], "r") as feats:
        names = list(geo["virtual"]["DUC1"].keys())
        assert names
        for n in io.list_h5_names(built["geo"]):
            g = geo[n]
            cam = {"model": g["camera"].attrs["model"], "width": int(g["camera"].attrs["width"]),
                   "height": int(g["camera"].attrs["height"]), "params": g["camera"][()].tolist()}
            T = g["cam_from_world"][()]
            p = g["points3d"][()].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            uv = p @ camera_matrix(cam).T
            uv = uv[:, :2] / uv[:, 2:] - 0.5
            kp = feats[n]["keypoints"][()].astype(np.float64)
            assert len(kp) == len(p) and (p[:, 2] > 0).all()
            assert np.abs(uv - kp).max() < 0.5
            sources = g["sources"].asstr()[()]
            assert 1 <= len(sources) <= B.default_conf["num_sources"] and all(s in feats for s in sources)
            si, sk = g["source_index"][()], g["source_keypoint"][()]
            assert si.shape == (len(kp),) and si.max() < len(sources)
            for j, s in enumerate(sources):  # each keypoint comes from a keypoint of its source's real group
                assert (sk[si == j] < feats[s]["keypoints"].shape[0]).all()


def test_resume_writes_nothing_twice(env, built, monkeypatch):
    calls = []
    real_write = B.write_group
    monkeypatch.setattr(B, "write_group", lambda fd, name, *a, **k: (calls.append((fd.filename, name)),
                                                                     real_write(fd, name, *a, **k)))
    before = io.list_h5_names(built["feats"])
    B.main(None, built["feats"], built["glob"], env["ckpt"], built["dir"] / "out", dataset=env["dataset"],
           views=env["sampled"])
    assert calls == [] and io.list_h5_names(built["feats"]) == before
    # a view missing from one of the three files is not done: it alone is rebuilt, in all three files
    name = env["views"][0]["name"]
    with h5py.File(built["geo"], "a") as fd:
        del fd[name]
    B.main(None, built["feats"], built["glob"], env["ckpt"], built["dir"] / "out", dataset=env["dataset"],
           views=env["sampled"])
    assert sorted(n for _, n in calls) == [name] * 3 and len({f for f, _ in calls}) == 3
    assert io.list_h5_names(built["feats"]) == before


def test_a_rebuild_reads_the_validity_of_the_views_it_rejected(env, built, monkeypatch, tmp_path):
    path = built["dir"] / "out" / B.VALIDITY_FILE
    verdicts = json.loads(path.read_text())["views"]
    kept = {v["name"] for v in env["views"]}
    rejected = [v["name"] for v in env["sampled"] if v["name"] not in kept]
    assert rejected and all(not verdicts[n]["valid"] for n in rejected) and all(verdicts[n]["valid"] for n in kept)
    out = tmp_path / "copy"
    shutil.copytree(built["dir"], out)
    feats, glob = out / built["feats"].name, out / built["glob"].name

    def check_again(self, view):
        raise AssertionError(f"{view['name']} validated again")
    with monkeypatch.context() as m:
        m.setattr(V.ViewValidator, "check", check_again)
        B.main(None, feats, glob, env["ckpt"], out / "out", dataset=env["dataset"], views=env["sampled"])
    # another virtual-views conf (its validity thresholds) checks them again
    checked = []
    real_check = V.ViewValidator.check
    monkeypatch.setattr(V.ViewValidator, "check", lambda self, view: (checked.append(view["name"]),
                                                                      real_check(self, view))[1])
    B.main(None, feats, glob, env["ckpt"], out / "out", dataset=env["dataset"], views=env["sampled"],
           virtual_conf={"min_coverage": 0.9})
    assert sorted(checked) == sorted(rejected)
    # a file of that name that is not ours is refused and left as it is
    (out / "out" / B.VALIDITY_FILE).write_text('{"mine": 1}')
    with pytest.raises(B.provenance.ProvenanceError, match="not a validity file of this package"):
        B.main(None, feats, glob, env["ckpt"], out / "out", dataset=env["dataset"], views=env["sampled"])
    assert (out / "out" / B.VALIDITY_FILE).read_text() == '{"mine": 1}'


def test_projected_mode_descriptors_are_the_rendered_ones(env, tmp_path):
    view = env["views"][1]
    feats, glob, geo = _build(env, tmp_path, mode="projected", views=[view], conf={"validate": False})
    provider = virtual_sources.SourceProvider(env["dataset"], feats, B.default_conf, torch.device("cpu"))
    names = provider.choose(view)
    with h5py.File(geo, "r") as fd:
        assert list(fd[view["name"]]["sources"].asstr()[()]) == names
    out = render(view["camera"], view["cam_from_world"], [provider.get(n) for n in names])
    with h5py.File(feats, "r") as fd:
        g = fd[view["name"]]
        assert g.attrs["rendernet_mode"] == "projected"
        assert np.array_equal(g["descriptors"][()], out["descriptors"].numpy().astype(np.float16))
        assert np.array_equal(g["keypoints"][()], out["keypoints"].numpy().astype(np.float16))
    # the same files cannot silently mix modes
    with pytest.raises(ValueError, match="conf.mode was projected, now rendernet"):
        B.main(None, feats, glob, env["ckpt"], tmp_path / "out", dataset=env["dataset"], views=[view],
               conf={"validate": False})
    # the teacher variant of the global descriptor needs no checkpoint and lands in the real space
    f2, g2, _ = _build(env, tmp_path / "teacher", mode="projected", views=[view], ckpt=None,
                       conf={"validate": False, "global_descriptor": "teacher"})
    with h5py.File(g2, "r") as fd:
        d = fd[view["name"]]["global_descriptor"][()].astype(np.float32)
    assert d.shape == (env["gmodel"].dim,) and abs(np.linalg.norm(d) - 1) < 1e-2


def test_render_image_mode(env, tmp_path):
    view = env["views"][0]
    feats, glob = _copy_files(env, tmp_path)
    with pytest.raises(FileNotFoundError, match="RenderImageNet checkpoint"):
        B.main(None, feats, glob, tmp_path / "missing.pt", tmp_path / "out", mode="render_image",
               dataset=env["dataset"], views=[view], conf={"validate": False})
    with pytest.raises(ValueError, match="not a RenderImageNet"):
        B.main(None, feats, glob, env["ckpt"], tmp_path / "out", mode="render_image",
               dataset=env["dataset"], views=[view], conf={"validate": False})
    net = RenderImageNet({"descriptor_dim": 64})
    ckpt = save_checkpoint(tmp_path / "rin.pt", net, {"model": net.conf}, TEACHERS)
    _, _, geo = _build(env, tmp_path, mode="render_image", views=[view], ckpt=ckpt, conf={"validate": False})
    with h5py.File(feats, "r") as fd:
        g = fd[view["name"]]
        assert g["descriptors"].shape == (64, len(g["keypoints"])) and g.attrs["rendernet_mode"] == "render_image"


def test_raw_global_target_is_whitened_like_the_real_ones(env, tmp_path):
    gm = env["gmodel"]
    ckpt = _checkpoint(tmp_path / "raw.pt", int(gm.mean.shape[-1]))  # RenderNet_G trained on the raw VLAD
    view = env["views"][2]
    feats, glob, _ = _build(env, tmp_path, views=[view], ckpt=ckpt, conf={"validate": False})
    with h5py.File(glob, "r") as fd:
        d = fd[view["name"]]["global_descriptor"][()]
        assert d.shape == fd[env["db"][0]]["global_descriptor"].shape == (gm.dim,)
    # it is the database's whitening applied to RenderNet_G's raw output
    provider = virtual_sources.SourceProvider(env["dataset"], feats, B.default_conf, torch.device("cpu"))
    out = render(view["camera"], view["cam_from_world"], [provider.get(n) for n in provider.choose(view)])
    inp = network_inputs([out], (view["camera"]["width"], view["camera"]["height"]))
    inp.pop("size")
    net, _ = load_model(ckpt)
    with torch.no_grad():
        g = net(inp)["global_descriptor"].double().numpy()
    assert np.abs(d.astype(np.float32) - gm.transform(g)[0]).max() < 2e-3


def test_bad_inputs_give_clear_errors(env, tmp_path):
    feats, glob = _copy_files(env, tmp_path)
    view = env["views"][0]
    far = {**view, "name": "virtual/DUC1/far/DUC_virtual_far_front_0.jpg",
           "cam_from_world": V.virtual_pose([500.0, 500.0, 1.5], 0.0)}
    with pytest.raises(ValueError, match="No source view for virtual view virtual/DUC1/far"):
        B.main(None, feats, glob, env["ckpt"], tmp_path / "out", dataset=env["dataset"], views=[far],
               conf={"validate": False})
    for teachers in ({"local": "superpoint", "global": "vlad"}, {"local": "xfeat", "global": "gem"}):
        bad = _checkpoint(tmp_path / "bad.pt", env["gmodel"].dim, teachers)
        with pytest.raises(ValueError, match="Teacher mismatch.*bad.pt"):
            B.main(None, feats, glob, bad, tmp_path / "out", dataset=env["dataset"], views=[view],
                   conf={"validate": False})
    bad = _checkpoint(tmp_path / "bad.pt", env["gmodel"].dim, {**TEACHERS, "global_fitted_on": "another-db"})
    with pytest.raises(ValueError, match="Global space mismatch.*another-db"):
        B.main(None, feats, glob, bad, tmp_path / "out", dataset=env["dataset"], views=[view],
               conf={"validate": False})
    bad = _checkpoint(tmp_path / "bad.pt", env["gmodel"].dim + 1)
    with pytest.raises(ValueError, match="global descriptors"):
        B.main(None, feats, glob, bad, tmp_path / "out", dataset=env["dataset"], views=[view],
               conf={"validate": False})
    with pytest.raises(FileNotFoundError, match="nope.h5"):
        B.main(None, tmp_path / "nope.h5", glob, env["ckpt"], tmp_path / "out", dataset=env["dataset"], views=[view])
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(b"not an hdf5 file")
    with pytest.raises(io.FormatError, match="corrupt.h5"):
        B.main(None, corrupt, glob, env["ckpt"], tmp_path / "out", dataset=env["dataset"], views=[view])
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        B.main(None, feats, glob, tmp_path / "none.pt", tmp_path / "out", dataset=env["dataset"], views=[view])
    assert not [n for n in io.list_h5_names(feats) if n.startswith("virtual/")]  # nothing was written
