"""RenderNet model: shapes, the residual design, one training step, teacher heads, checkpoints."""

import pytest
import torch
import torch.nn.functional as F
from kornia.feature.xfeat import XFeatModel

from hloc_rendernet.rendernet import (RenderNet, load_checkpoint, load_model, save_checkpoint,
                                      xfeat_descriptor_head)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _batch(n, H, W, B=2, seed=0, keypoints=0):
    g = torch.Generator().manual_seed(seed)
    mask = (torch.rand(B, 1, H // 8, W // 8, generator=g) > 0.3).float()
    image_mask = F.interpolate(mask, scale_factor=8.0, mode="nearest")
    data = {"image": torch.rand(B, 3, H, W, generator=g) * image_mask, "image_mask": image_mask,
            "features": torch.randn(B, n, H // 8, W // 8, generator=g) * mask, "feature_mask": mask}
    if keypoints:
        data["keypoints"] = torch.rand(B, keypoints, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])
    return data


@pytest.mark.parametrize("n,m,H,W", [(64, 256, 64, 96), (256, 128, 120, 160), (64, 512, 40, 56), (128, 64, 32, 64)])
def test_shapes(n, m, H, W):
    torch.manual_seed(0)
    net = RenderNet({"descriptor_dim": n, "global_dim": m}).eval()
    with torch.no_grad():
        out = net(_batch(n, H, W, keypoints=7))
    assert out["dense_descriptors"].shape == (2, n, H // 8, W // 8)
    assert out["global_descriptor"].shape == (2, m)
    assert out["descriptors"].shape == (2, n, 7)
    assert torch.allclose(out["global_descriptor"].norm(dim=-1), torch.ones(2), atol=1e-5)
    assert torch.allclose(out["descriptors"].norm(dim=1), torch.ones(2, 7), atol=1e-5)


def test_bad_shapes():
    net = RenderNet({"descriptor_dim": 64, "global_dim": 32}).eval()
    data = _batch(64, 64, 64)
    with pytest.raises(ValueError, match="multiples of 8"):
        net({**data, "image": data["image"][..., :60]})
    with pytest.raises(ValueError, match="features must be"):
        net({**data, "features": data["features"][:, :32]})
    with pytest.raises(KeyError, match="features"):
        net({"image": data["image"]})


def test_residual_returns_projected_features_before_training():
    torch.manual_seed(0)
    data = _batch(64, 40, 56)  # not multiples of 32: padded inside
    for mode in ("eval", "train"):
        net = RenderNet({"descriptor_dim": 64, "global_dim": 32})
        getattr(net, mode)()
        with torch.no_grad():
            dense = net(data)["dense_descriptors"]
        m = data["feature_mask"].bool().expand_as(dense)
        assert torch.equal(dense[m], data["features"][m])
    plain = RenderNet({"descriptor_dim": 64, "global_dim": 32, "residual": False}).eval()
    with torch.no_grad():
        dense = plain(data)["dense_descriptors"]
    assert not torch.allclose(dense[m], data["features"][m])


@pytest.mark.parametrize("residual", [True, False])
def test_one_step_decreases_both_losses(residual):
    torch.manual_seed(0)
    n, m = 64, 128
    net = RenderNet({"descriptor_dim": n, "global_dim": m, "residual": residual}).train()
    data = _batch(n, 32, 64, B=2, seed=1)
    g = torch.Generator().manual_seed(2)
    g_target = F.normalize(torch.randn(2, m, generator=g), dim=-1)
    d_target = torch.randn(2, n, 4, 8, generator=g)
    M = data["feature_mask"]

    def losses():
        out = net(data)
        lg = ((out["global_descriptor"] - g_target) ** 2).sum(-1).mean()
        ll = (((out["dense_descriptors"] - d_target) ** 2) * M).sum() / (M.sum() * n)
        return lg, ll

    opt = torch.optim.Adam(net.trainable_parameters(), lr=1e-3)
    lg0, ll0 = losses()
    opt.zero_grad()
    (lg0 + ll0).backward()
    opt.step()
    with torch.no_grad():
        lg1, ll1 = losses()
    assert lg1 < lg0 and ll1 < ll0, (lg0, lg1, ll0, ll1)


def test_heads_from_teacher_are_frozen():
    torch.manual_seed(0)
    teacher = XFeatModel()
    net = RenderNet({"descriptor_dim": 64, "global_dim": 32, "global_head_dim": 16}).train()
    fc_w, fc_b = torch.randn(32, 16), torch.randn(32)
    assert net.init_heads_from_teacher(xfeat_descriptor_head(teacher), (fc_w, fc_b)) == ["head", "fc"]
    assert torch.equal(net.head.weight, teacher.block_fusion[2].weight)
    frozen = net.frozen_parameters()
    assert len(frozen) == 4 and all(not p.requires_grad for p in frozen)
    before = [p.clone() for p in frozen]
    opt = torch.optim.SGD(net.trainable_parameters(), lr=0.1)
    out = net(_batch(64, 32, 32))
    (out["dense_descriptors"].square().mean() + out["global_descriptor"].sum()).backward()
    opt.step()
    assert all(torch.equal(a, b) for a, b in zip(before, frozen))
    with pytest.raises(ValueError, match="local teacher head"):
        RenderNet({"descriptor_dim": 256, "global_dim": 32}).init_heads_from_teacher(xfeat_descriptor_head(teacher))


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    conf = {"descriptor_dim": 64, "global_dim": 32}
    net = RenderNet(conf)
    net.init_heads_from_teacher(torch.nn.Conv2d(64, 64, 1))
    opt = torch.optim.Adam(net.trainable_parameters(), lr=1e-3)
    out = net.train()(_batch(64, 32, 32))
    out["global_descriptor"].sum().backward()
    opt.step()
    teachers = {"local": "xfeat", "global": "gem"}
    path = save_checkpoint(tmp_path / "ckpt.pth", net, {"model": conf, "lr": 1e-3, "sizes": (64, 64)}, teachers,
                           optimizer=opt, step=7, extra={"val_loss": 0.5})
    raw = torch.load(str(path), weights_only=True)
    assert raw["step"] == 7 and raw["teachers"] == teachers and raw["conf"]["sizes"] == [64, 64]
    model, ckpt = load_model(path, expected_teachers=teachers)
    assert ckpt["extra"] == {"val_loss": 0.5} and model.frozen_modules() == ["head"]
    assert not model.head.weight.requires_grad
    opt2 = torch.optim.Adam(model.trainable_parameters(), lr=1e-3)
    opt2.load_state_dict(ckpt["optimizer"])
    data = _batch(64, 32, 32, seed=3)
    with torch.no_grad():
        a, b = net.eval()(data), model(data)
    assert torch.equal(a["dense_descriptors"], b["dense_descriptors"])
    assert torch.equal(a["global_descriptor"], b["global_descriptor"])
    via_conf = RenderNet({**conf, "weights": str(path), "expected_teachers": {"local": "xfeat"}}).eval()
    with torch.no_grad():
        assert torch.equal(via_conf(data)["global_descriptor"], a["global_descriptor"])

    with pytest.raises(ValueError, match=r"superpoint.*xfeat|xfeat.*superpoint"):
        load_checkpoint(path, expected_teachers={"local": "superpoint", "global": "gem"})
    with pytest.raises(ValueError, match="ckpt.pth"):
        load_model(path, expected_teachers={"global": "netvlad"})
    (tmp_path / "bad.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pth"):
        load_checkpoint(tmp_path / "bad.pth")


def test_inference_stem_matches_plain_path():
    """The channels-last, BN-folded path used in CPU inference (no grad) gives the plain forward's outputs."""
    torch.manual_seed(0)
    net = RenderNet({"descriptor_dim": 64, "global_dim": 32}).eval()
    for m in net.modules():  # non-trivial BN statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 2.0)
    data = _batch(64, 96, 128, keypoints=5)
    with torch.no_grad():
        fast = net(data)
    with torch.enable_grad():  # the plain path (as in training)
        plain = net(data)
    for k in ("dense_descriptors", "global_descriptor", "descriptors"):  # equal up to float32 rounding: the
        # inference path folds each BN into its convolution (max abs difference 3.6e-6 of outputs up to 4.1 here)
        ref = plain[k].detach()
        assert float((fast[k] - ref).abs().max()) <= 1e-5 * float(ref.abs().max()), k
