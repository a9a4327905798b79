"""Distillation training: the loss falls on a fixed batch, checkpoints, exact resume, fine-tuning sources, teachers."""

import copy
import json

import cv2
import numpy as np
import pytest
import torch

from hloc_rendernet import provenance
from hloc_rendernet import train as T
from hloc_rendernet import train_data as D
from hloc_rendernet import train_losses as L
from hloc_rendernet.datasets.inloc import parse_cutout_name
from hloc_rendernet.rendernet import load_checkpoint
from hloc_rendernet.train_plot import plot_losses

from conftest import TruePoses


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tiny):
    return tiny


def _conf(dataset, **train):
    return {"data": {"scannet_dir": str(dataset / "scannet"), "image_size": [160, 120], "val_split": "frames",
                     "num_sources": 3},
            "teachers": {"local": {"max_keypoints": 256}},
            "train": {"epochs": 2, "pairs_per_epoch": 2, "batch_size": 2, "val_pairs": 2, "progress": False,
                      "checkpoint_every": 1, **train}}


def _params(path):
    return torch.load(path, weights_only=True)["model"]


def _train_steps(model, batch, loss_conf, steps=6) -> list[dict]:
    """Adam steps of RenderNet on one fixed batch; the losses (floats) of each step."""
    opt = torch.optim.Adam(model.trainable_parameters(), lr=1e-3)
    model.train()
    history = []
    for _ in range(steps):
        losses = L.distillation_loss(model(batch), batch, loss_conf)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        history.append({k: float(v.detach()) for k, v in losses.items()})
    return history


def _fixed_batch(conf: dict, tmp_path, **batch_kwargs):
    """(batch of 2 pretraining targets with 3 sources each, a seeded RenderNet with the teachers' heads,
    the targets, their source candidates)."""
    teacher = T.get_model("xfeat")({**conf["teachers"]["local"], "dense": True}).eval()
    views, groups, orders, train_m, *_ = D._scannet_frames(conf)
    frames = D.FrameSet(views, groups, orders, (160, 120), teacher, "cpu")
    targets = [int(i) for i in np.flatnonzero(train_m)[:2]]
    cands = [D.neighbour_candidates(frames, t, train_m, 10, 1.5, 0.5, 8) for t in targets]
    gm = T._global_model(conf, "pretrain", tmp_path, frames, np.flatnonzero(train_m), 0)
    batch = D.make_batch(frames, targets, [list(c[:3]) for c in cands], {}, **batch_kwargs)
    torch.manual_seed(0)
    model = T.build_model(conf, teacher, gm, 64)
    T.init_heads(conf, model, teacher, gm)
    return batch, model, targets, cands


def test_fixed_batch_losses_decrease(dataset, tmp_path):
    conf = T.load_conf(_conf(dataset))
    batch, model, targets, cands = _fixed_batch(conf, tmp_path)
    assert all(len(c) and t not in c for t, c in zip(targets, cands))
    assert {"head", "fc"} <= set(model.frozen_modules())
    assert batch["image"].shape[-2:] == (96, 160)  # XFeat's network size of 160 x 120
    assert batch["features"].shape == batch["target_dense"].shape == (2, 64, 12, 20)
    history = _train_steps(model, batch, conf["loss"])
    (g0, l0), (g1, l1) = [(h["global"], h["local"]) for h in (history[0], history[-1])]
    assert g1 < g0 and l1 < l0, history


@pytest.mark.parametrize("keypoint_loss,keypoint_form", [("distance", "keypoint_residual"),
                                                         ("contrastive", "keypoint_correction")])
def test_keypoint_local_loss_falls_against_a_fixed_projected_reference(dataset, tmp_path, keypoint_loss,
                                                                       keypoint_form):
    conf = T.load_conf({**_conf(dataset), "loss": {"local_at": "keypoints", "max_keypoints": 64,
                                                   "keypoint_loss": keypoint_loss, "keypoint_form": keypoint_form}})
    batch, model, *_ = _fixed_batch(conf, tmp_path, max_keypoints=64)
    K = batch["kp"].shape[1]
    assert 0 < K <= 64 and batch["kp_descriptors"].shape == (2, 64, K) and batch["kp_valid"].shape == (2, K)
    assert batch["kp_valid"].any(1).all()
    with pytest.raises(ValueError, match="local_at"):
        L.distillation_loss(model(batch), batch, {**conf["loss"], "local_at": "pixels"})
    cells = L.distillation_loss(model(batch), batch, {**conf["loss"], "local_at": "cells"})
    assert "local_projected" in cells and cells["local"] != cells["local_projected"]
    history = _train_steps(model, batch, conf["loss"])
    assert history[-1]["local"] < history[0]["local"], history
    assert history[-1]["local_projected"] == pytest.approx(history[0]["local_projected"])  # a fixed reference
    if keypoint_loss == "contrastive":
        assert {"local_distance", "local_projected_contrastive"} <= set(history[0])
    with pytest.raises(ValueError, match="keypoint_loss"):
        L.distillation_loss(model(batch), batch, {**conf["loss"], "keypoint_loss": "triplet"})


def test_keypoint_contrastive_ranks_the_own_teacher_descriptor_and_ignores_padding():
    g = torch.Generator().manual_seed(0)
    target = torch.nn.functional.normalize(torch.randn(2, 16, 10, generator=g), dim=1)
    valid = torch.ones(2, 10, dtype=torch.bool)
    valid[1, 7:] = False
    noisy = torch.nn.functional.normalize(target + 0.3 * torch.randn(2, 16, 10, generator=g), dim=1)
    own = L.keypoint_contrastive(noisy, target, valid, 0.05)
    swapped = L.keypoint_contrastive(noisy.roll(1, dims=2), target, valid, 0.05)  # each picks a neighbour's
    assert own < swapped
    padded = noisy.clone()
    padded[1, :, 7:] = torch.randn(16, 3, generator=g)  # padding keypoints change nothing
    assert L.keypoint_contrastive(padded, target, valid, 0.05) == pytest.approx(float(own))


def test_contrastive_loss_with_a_distance_term():
    g = torch.Generator().manual_seed(1)
    valid = torch.ones(2, 10, dtype=torch.bool)
    base = {**L.default_conf, "local_at": "keypoints", "keypoint_loss": "contrastive"}
    kp = torch.rand(2, 10, 2, generator=g) * 100 + 10
    dense = torch.randn(2, 16, 16, 16, generator=g)
    batch = {"kp": kp, "kp_valid": valid, "kp_image_size": torch.tensor([[128, 128]] * 2), "target_dense": dense,
             "kp_descriptors": torch.randn(2, 16, 10, generator=g), "target_global": torch.zeros(2, 4),
             "features": torch.zeros(2, 16, 16, 16), "feature_mask": torch.zeros(2, 1, 16, 16)}
    pred = {"global_descriptor": torch.zeros(2, 4), "dense_descriptors": torch.randn(2, 16, 16, 16, generator=g)}
    plain = L.distillation_loss(pred, batch, base)
    weighted = L.distillation_loss(pred, batch, {**base, "distance_weight": 2.0})
    # local = InfoNCE + w * distance, and the projected reference in the same terms
    assert float(weighted["local"]) == pytest.approx(float(plain["local"]) + 2.0 * float(plain["local_distance"]))
    assert float(weighted["local_projected_contrastive"]) == pytest.approx(
        float(plain["local_projected_contrastive"]) + 2.0 * float(plain["local_projected"]))


def test_a_neutral_new_loss_key_keeps_old_run_records():
    conf = T.load_conf({"loss": {"local_at": "keypoints", "keypoint_loss": "contrastive"}})
    assert conf["loss"]["distance_weight"] == 0.0
    old = copy.deepcopy(conf)
    del old["loss"]["distance_weight"]  # a run folder recorded before the key existed
    assert provenance.same(T.run_record(old), T.run_record(conf))
    other = T.load_conf({"loss": {"local_at": "keypoints", "keypoint_loss": "contrastive", "distance_weight": 1.0}})
    assert not provenance.same(T.run_record(other), T.run_record(conf))


@pytest.mark.slow
def test_checkpoint_and_exact_resume(dataset, tmp_path):
    # Uninterrupted: 2 epochs x 1 step = 2 steps.
    full = T.main(_conf(dataset), tmp_path / "full")
    ckpt = torch.load(full, weights_only=True)
    assert ckpt["step"] == 2 and ckpt["conf"]["data"]["image_size"] == [160, 120]
    assert ckpt["teachers"]["local"] == "xfeat" and ckpt["teachers"]["global"] == "gem"
    assert ckpt["optimizer"] is not None and isinstance(ckpt["extra"]["rng"]["torch"], torch.Tensor)
    log = json.loads((tmp_path / "full" / "pretrain" / T.LOG).read_text())
    assert len(log["epochs"]) == 2 and all("val_total" in e and "train_local" in e for e in log["epochs"])
    assert (tmp_path / "full" / "pretrain" / T.BEST).exists()
    # Interrupted after 1 step, then resumed.
    part = T.main(_conf(dataset, max_steps=1), tmp_path / "part")
    assert torch.load(part, weights_only=True)["step"] == 1
    resumed = T.main(_conf(dataset), tmp_path / "part", resume=True)
    assert torch.load(resumed, weights_only=True)["step"] == 2
    a, b = _params(full), _params(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    log_b = json.loads((tmp_path / "part" / "pretrain" / T.LOG).read_text())
    assert [e["train_total"] for e in log_b["epochs"]] == [e["train_total"] for e in log["epochs"]]

    # A checkpoint whose teacher does not match: a clear error.
    bad = _conf(dataset)
    bad["teachers"]["global"] = {"name": "vlad"}
    with pytest.raises(ValueError, match="teachers"):
        T.main(bad, tmp_path / "full", resume=True)
    with pytest.raises(ValueError, match="teachers"):
        load_checkpoint(full, {"local": "superpoint"})


def test_finetune_never_uses_target_as_source(dataset, tmp_path, monkeypatch):
    from hloc_rendernet.datasets.inloc import InLocDataset
    db = InLocDataset(dataset)
    first_scan = parse_cutout_name(db.database_names(["DUC1"])[0]).scan
    names = [n for n in db.database_names(["DUC1"])
             if parse_cutout_name(n).scan == first_scan and parse_cutout_name(n).pitch == 0]
    assert len(names) == 12
    seen = []
    make_batch = D.make_batch

    def spy(frames, targets, sources, *args):
        seen.extend((frames.views[t].name, [frames.views[s].name for s in ss]) for t, ss in zip(targets, sources))
        return make_batch(frames, targets, sources, *args)

    monkeypatch.setattr(T, "make_batch", spy)  # where train_stage looks it up
    conf = _conf(dataset)
    conf["data"]["scannet_dir"] = None
    conf["finetune"] = {"names": names, "val_frame_every": 4, "epochs": 1, "pairs_per_epoch": 4,
                        "min_cos": 0.8, "max_distance": 0.5}
    out = T.main(conf, tmp_path / "ft", finetune_dir=dataset)
    assert out == tmp_path / "ft" / "finetune" / T.CHECKPOINT
    ckpt = load_checkpoint(out, {"local": "xfeat", "global": "gem"})
    assert ckpt["extra"]["stage"] == "finetune"
    plot = cv2.imread(str(out.parent / T.LOSS_PLOT))  # the stage's losses per epoch, beside its log
    assert plot is not None and plot.shape == (420, 720, 3) and (plot < 128).any(axis=2).mean() > 0.005
    assert len(seen) >= 4
    for target, sources in seen:
        assert sources and target not in sources
        # yaw neighbours of the same scan (cos >= 0.8: 30 degrees apart)
        ty = parse_cutout_name(target).yaw
        assert all(min(abs(parse_cutout_name(s).yaw - ty), 360 - abs(parse_cutout_name(s).yaw - ty)) == 30
                   for s in sources)


def test_finetune_keeps_the_pretraining_teacher(dataset, tmp_path):
    # finetune.global_model_path "pretrain": the generic teacher fitted on the sequences is the fine-tuning target
    # too (not one fitted on the database), and the database is described with it (extract_global --fixed_model)
    from hloc_rendernet.datasets.inloc import InLocDataset
    names = InLocDataset(dataset).database_names(["DUC1"])[:12]
    conf = _conf(dataset, epochs=1)
    conf["finetune"] = {"names": names, "val_frame_every": 4, "epochs": 1, "pairs_per_epoch": 2,
                        "global_model_path": T.PRETRAIN_TEACHER}
    no_pretrain = {**conf, "data": {**conf["data"], "scannet_dir": None}}
    with pytest.raises(FileNotFoundError, match="no pretraining teacher .*pretrain/global-teacher.npz"):
        T.main(no_pretrain, tmp_path / "alone", finetune_dir=dataset)
    out = T.main(conf, tmp_path / "run", finetune_dir=dataset)
    pre, fine = tmp_path / "run" / "pretrain", tmp_path / "run" / "finetune"
    assert (fine / T.GLOBAL_TEACHER).read_bytes() == (pre / T.GLOBAL_TEACHER).read_bytes()
    tags = [load_checkpoint(p)["teachers"]["global_fitted_on"] for p in (pre / T.CHECKPOINT, out)]
    assert tags[0] == tags[1] and tags[0].startswith("pretrain-")


def test_loss_plot_draws_the_curves_of_the_log(tmp_path):
    epochs = [{"epoch": i, "train_total": 5.0 - 0.3 * i, "val_total": 5.2 - 0.2 * i, "train_local": 3.0 - 0.2 * i}
              for i in range(4)]
    path = plot_losses(epochs, tmp_path / "x.png", "pretrain")
    img = cv2.imread(str(path))
    assert img.shape == (420, 720, 3) and not (tmp_path / "x.png.tmp").exists()
    red = (img[..., 2] > 150) & (img[..., 0] < 90) & (img[..., 1] < 90)  # train_local's colour; no global curve
    blue = (img[..., 0] > 150) & (img[..., 2] < 60)
    assert red.sum() > 200 and blue.sum() == 0
    one = cv2.imread(str(plot_losses(epochs[:1], tmp_path / "one.png")))  # one epoch: points, no error
    assert one is not None
    green = lambda im: (im[..., 1] > 120) & (im[..., 0] < 100) & (im[..., 2] < 100)  # noqa: E731
    assert green(img).sum() == 0
    ref = [{**e, "val_local_projected_contrastive": 3.4} for e in epochs]
    with_ref = cv2.imread(str(plot_losses(ref, tmp_path / "ref.png", reference="val_local_projected_contrastive")))
    assert green(with_ref).sum() > 100  # the projected descriptors' loss, drawn beside val_local
    assert T.local_reference({"local_at": "keypoints", "keypoint_loss": "contrastive"}) == \
        "local_projected_contrastive"
    assert T.local_reference({"local_at": "keypoints", "keypoint_loss": "distance"}) == "local_projected"
    assert T.local_reference({"local_at": "cells", "keypoint_loss": "distance"}) is None


# ---------------------------------------------------------------------------------------------
# RenderImageNet (model.architecture: render_image) with the same script


def _ri_conf(dataset, **train):
    conf = _conf(dataset, **train)
    conf["model"] = {"architecture": "render_image", "channels": 8, "max_channels": 16}
    return conf


def test_render_image_fixed_batch_loss_decreases(dataset):
    conf = T.load_conf(_ri_conf(dataset))
    teacher = T.get_model("xfeat")({**conf["teachers"]["local"], "dense": True}).eval().requires_grad_(False)
    views, groups, orders, train_m, *_ = D._scannet_frames(conf)
    frames = D.FrameSet(views, groups, orders, (160, 120), teacher, "cpu")
    targets = [int(i) for i in np.flatnonzero(train_m)[:2]]
    cands = [D.neighbour_candidates(frames, t, train_m, 10, 1.5, 0.5, 8) for t in targets]
    batch = D.make_batch(frames, targets, [list(c[:3]) for c in cands], {})
    assert batch["target_image"].shape == batch["image"].shape == (2, 3, 96, 160)
    # the target image is what the teacher's map was computed on
    assert torch.allclose(teacher.dense_forward(batch["target_image"])[0], batch["target_dense"], atol=1e-4)
    torch.manual_seed(0)
    model = T.build_render_image_model(conf, 64).train()
    with torch.no_grad():  # untrained: returns I_p
        assert torch.equal(model(batch)["image"], batch["image"].clamp(0, 1))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    history = []
    for _ in range(6):
        losses = L.render_image_loss(model(batch), batch, conf["loss"], teacher)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        history.append({k: float(v.detach()) for k, v in losses.items()})
    assert history[0]["image"] == pytest.approx(history[0]["ip_image"])
    assert history[-1]["total"] < history[0]["total"] and history[-1]["image"] < history[0]["image"], history
    assert not any(p.grad is not None for p in teacher.parameters())  # frozen, but differentiated through


@pytest.fixture(scope="module")
def render_image_run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("render_image")
    return out, T.main(_ri_conf(dataset), out / "full")


def test_render_image_checkpoint_and_exact_resume(dataset, render_image_run, tmp_path):
    from hloc_rendernet import render_image_net as RI

    out, full = render_image_run
    log = json.loads((out / "full" / "pretrain" / T.LOG).read_text())
    assert len(log["epochs"]) == 2
    assert all({"train_image", "train_feature", "val_image", "val_image_valid", "val_ip_image", "val_ip_feature"}
               <= set(e) for e in log["epochs"])
    ckpt = torch.load(full, weights_only=True)
    assert set(ckpt["teachers"]) == {"local", "global", "global_fitted_on"} and ckpt["step"] == 2
    net, _ = RI.load_render_image_net(full, {"local": "xfeat", "global": "gem"})
    assert isinstance(net, RI.RenderImageNet) and net.conf["channels"] == 8
    # interrupted after one step and resumed: the uninterrupted run's parameters
    T.main(_ri_conf(dataset, max_steps=1), tmp_path / "part")
    resumed = T.main(_ri_conf(dataset), tmp_path / "part", resume=True)
    a, b = _params(full), _params(resumed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # the other architecture's checkpoint is refused
    with pytest.raises(ValueError, match="'render_image' checkpoint"):
        T.main(_conf(dataset), tmp_path / "part", resume=True)


def test_render_image_finetune_and_build_virtual_db(dataset, render_image_run, tmp_path, monkeypatch):
    import h5py

    from hloc_rendernet import build_virtual_db as B
    from hloc_rendernet import extract_features, extract_global
    from hloc_rendernet.datasets import inloc

    monkeypatch.setattr(inloc, "InLocDataset", TruePoses)  # the one fine-tuning opens too
    db = TruePoses(dataset)
    scan = parse_cutout_name(db.database_names(["DUC1"])[0]).scan
    names = [n for n in db.database_names(["DUC1"])
             if parse_cutout_name(n).scan == scan and parse_cutout_name(n).pitch == 0]
    conf = _ri_conf(dataset)
    conf["data"]["scannet_dir"] = None
    conf["finetune"] = {"names": names, "val_frame_every": 4, "epochs": 1, "pairs_per_epoch": 2,
                        "min_cos": 0.8, "max_distance": 0.5, "init": str(render_image_run[1])}
    ft = T.main(conf, tmp_path / "ft", finetune_dir=dataset)
    assert torch.load(ft, weights_only=True)["extra"]["stage"] == "finetune"

    # build_virtual_db in render_image mode accepts it (gem global features, as the checkpoint's teachers say)
    feats = extract_features.main(extract_features.confs["xfeat"], dataset, feature_path=tmp_path / "feats.h5",
                                  image_list=names)
    glob = extract_global.main(extract_global.confs["gem"], dataset, db_list=names,
                               global_path=tmp_path / "global-feats.h5")
    view = {"name": "virtual/DUC1/x/DUC_virtual_0.jpg", "camera": db.database_view(names[0]).camera,
            "cam_from_world": db.database_view(names[1]).cam_from_world, "floor": "DUC1"}
    B.main(None, feats, glob, ft, tmp_path / "vdb", mode="render_image", dataset=db, views=[view],
           conf={"validate": False})
    with h5py.File(feats, "r") as fd:
        g = fd[view["name"]]
        assert g.attrs["rendernet_mode"] == "render_image" and g["descriptors"].shape == (64, len(g["keypoints"]))


def test_the_long_cpu_schedule_conf():
    # confs/train_long_cpu.yaml: at least 10,000 pretraining steps on the sequences preset, then fine-tuning toward
    # the pretraining's generic global teacher; the same loss and batch as train_cpu.yaml (only data and steps differ)
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "confs"
    long, short = T.load_conf(root / "train_long_cpu.yaml"), T.load_conf(root / "train_cpu.yaml")
    steps = long["train"]["epochs"] * -(-long["train"]["pairs_per_epoch"] // long["train"]["batch_size"])
    assert steps >= 10_000
    assert long["data"]["synthetic"] == {"preset": "sequences", "seed": 0}
    assert long["finetune"]["global_model_path"] == T.PRETRAIN_TEACHER and long["cache"]["teacher"]
    for key in ("loss", "model", "teachers", "render", "seed"):
        assert long[key] == short[key], key
    assert long["train"]["batch_size"] == short["train"]["batch_size"]
    assert long["data"]["image_size"] == short["data"]["image_size"]
