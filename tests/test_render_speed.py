"""The fast paths of the renderer and of RenderNet give the outputs of the plain ones.

- render: the colours, coarse depth and masks equal (bit for bit) a direct implementation of the splat as it was
  written before the compaction (every point scattered, a trash bin for the invalid ones, one min filter per
  radius); a source outside the target's frustum, skipped whole, changes nothing; the frustum test never skips
  a box that has a point inside.
- RenderNet: the CPU inference path (BN folded into the convolutions, channels-last) equals the plain module
  path within float32 rounding (1e-5 of the output's scale) for several confs and sizes, and its folded
  weights follow every change of the weights (load_state_dict, an optimizer step, a training-mode forward).
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hloc_rendernet.datasets import synthetic
from hloc_rendernet.geometry import camera_matrix, look_at_rotation, pose_matrix
from hloc_rendernet.render import (SourceView, _outside, _source_points, _tensor, default_conf, feature_grid_size,
                                   render)
from hloc_rendernet.rendernet import RenderNet

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def case():
    """A tiny floor, its 160 x 120 cutout camera, 4 cutouts of scan 0 (one of them facing away from the
    target) and a target 0.5 m off the scan, between two cutouts."""
    scene = synthetic.build_floor("tiny", 0, "DUC1")
    cam = synthetic.cutout_camera("tiny")
    T_ws = scene.scans[0][1]
    rng = np.random.default_rng(0)
    srcs = []
    for yaw in (0, 30, 60, 180):
        T = synthetic.cutout_pose(T_ws, yaw, 0)
        rgb, xyz = synthetic.render_view(scene, cam, T)
        H, W = xyz.shape[:2]
        h, w = feature_grid_size(W, H)
        ok = np.flatnonzero(np.isfinite(xyz).all(-1).ravel())
        pick = rng.choice(ok, size=200, replace=False)
        feats = {"dense_descriptors": torch.from_numpy(rng.normal(size=(8, h, w)).astype(np.float32)),
                 "keypoints": torch.from_numpy(np.stack([pick % W, pick // W], -1).astype(np.float32)),
                 "scores": torch.from_numpy(rng.uniform(0.1, 1, len(pick)).astype(np.float32)),
                 "descriptors": torch.from_numpy(rng.normal(size=(8, len(pick))).astype(np.float32))}
        srcs.append(SourceView.from_arrays(rgb, xyz, cam, T, feats, name=f"0/{yaw}"))
    c = T_ws[:3, 3] + np.array([0.4, 0.3, 0.0])
    R = look_at_rotation(15, 0) @ T_ws[:3, :3].T
    return cam, pose_matrix(R, -R @ c), srcs


def reference_splat(camera, cam_from_world, sources, conf=default_conf):
    """The colours, coarse depth and mask of one target, as render() computed them before the compaction."""
    W, H = camera["width"], camera["height"]
    HW, trash = H * W, H * W
    K = _tensor(camera_matrix(camera))
    P = K @ _tensor(cam_from_world, torch.float64).float()[:3]
    rel, tol, min_depth, R_max = (conf["depth_tolerance"], conf["depth_tolerance_abs"], conf["min_depth"],
                                  conf["zbuffer_radius"])
    zb = torch.full((HW + 1,), float("inf"))
    pairs = []
    for s in sources:
        pts = s.xyz.reshape(-1, 3)
        valid = torch.isfinite(pts).all(-1)
        pts, col = pts[valid], s.image.reshape(3, -1).T[valid].float()
        Ts = s.cam_from_world.float()
        z_src = pts @ Ts[2, :3] + Ts[2, 3]
        uvw = torch.addmm(P[:, 3], pts, P[:, :3].T)
        z = uvw[:, 2]
        uvi = (uvw[:, :2] / z[:, None]).floor_()
        ui, vi = uvi[:, 0], uvi[:, 1]
        ok = (z > min_depth) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        idx = torch.where(ok, (ui + vi * W).long(), trash)
        zb.scatter_reduce_(0, idx, z, reduce="amin", include_self=True)
        f = lambda K_: torch.sqrt(K_[0, 0] * K_[1, 1])  # noqa: E731
        mag = z_src / z * (f(K) / f(_tensor(camera_matrix(s.camera))))
        rad = torch.ceil((mag - 1.1) / 2).clamp_(0, R_max)
        sel = torch.nonzero((rad > 0) & (idx != trash)).squeeze(1)
        pairs.append((idx, z, col, (idx[sel], z[sel], rad[sel])))
    zbuf = zb[:-1].view(1, 1, H, W)
    r_used = int(max(float(big[2].max()) if len(big[2]) else 0.0 for *_, big in pairs))
    for r in range(1, r_used + 1):
        zr = torch.full((HW + 1,), float("inf"))
        for *_, (idx, z, rad) in pairs:
            zr.scatter_reduce_(0, torch.where(rad == r, idx, trash), z, reduce="amin", include_self=True)
        zbuf = torch.minimum(zbuf, -F.max_pool2d(-zr[:-1].view(1, 1, H, W), 2 * r + 1, stride=1, padding=r))
    p = F.pad(zbuf, (1, 1, 1, 1), value=float("inf"))
    at = lambda dy, dx: p[..., 1 + dy:1 + dy + H, 1 + dx:1 + dx + W]  # noqa: E731
    fill = torch.minimum(torch.maximum(at(0, -1), at(0, 1)), torch.maximum(at(-1, 0), at(1, 0)))
    zbuf = torch.minimum(zbuf, fill).view(H, W)
    zflat = torch.cat([zbuf.reshape(-1), torch.full((1,), float("inf"))])
    count, csum = torch.zeros(HW + 1), torch.zeros((HW + 1, 3))
    for idx, z, col, _ in pairs:
        idx = torch.where(z <= zflat[idx] * (1 + rel) + tol, idx, trash)
        count += torch.bincount(idx, minlength=HW + 1)
        csum.index_add_(0, idx, col)
    image = (csum[:-1] / count[:-1].clamp(min=1)[:, None]).view(H, W, 3).permute(2, 0, 1)
    return image, count[:-1].view(H, W) > 0, zbuf


def fresh(sources):
    """The same views with empty caches."""
    return [SourceView(s.image, s.xyz, s.camera, s.cam_from_world, s.dense, s.keypoints, s.scores,
                       s.descriptors, s.name) for s in sources]


@pytest.mark.parametrize("magnified", [False, True])
def test_splat_equals_reference(case, magnified):
    cam, T, srcs = case
    if magnified:  # a target of twice the focal length: source pixels spread over 2 - 4 target pixels (radius 1, 2)
        cam = {**cam, "params": [2 * cam["params"][0], *cam["params"][1:]]}
    out = render(cam, T, fresh(srcs))
    image, mask, depth = reference_splat(cam, T, srcs)
    assert 0.1 < float(mask.float().mean()) < 1.0  # a partial view (holes where magnified)
    assert torch.equal(out["depth"], depth)
    assert torch.equal(out["image_mask"], mask)
    assert torch.equal(out["image"], image)


def test_source_outside_the_frustum_changes_nothing(case):
    cam, T, srcs = case
    P = _tensor(camera_matrix(cam)) @ _tensor(T, torch.float64).float()[:3]
    behind = srcs[3]  # yaw 180: faces away from the target
    assert _outside(_source_points(behind)[3], P, cam["width"], cam["height"], default_conf["min_depth"])
    a, b = render(cam, T, fresh(srcs)), render(cam, T, fresh(srcs[:3]))
    for k in ("image", "image_mask", "depth", "features", "feature_mask"):
        assert torch.equal(a[k], b[k]), k
    assert not bool((a["source"] == 3).any())


def test_frustum_test_never_skips_a_visible_box():
    """Random boxes and cameras: whenever a point of the box lands in a pixel, _outside is False."""
    g = torch.Generator().manual_seed(0)
    cam = synthetic.cutout_camera("tiny")
    W, H = cam["width"], cam["height"]
    K = _tensor(camera_matrix(cam))
    skipped = 0
    for _ in range(300):
        lo = torch.randn(3, generator=g) * 3
        box = torch.stack([lo, lo + torch.rand(3, generator=g) * 2]).double()
        R = torch.linalg.qr(torch.randn(3, 3, generator=g))[0]
        P = K @ torch.cat([R, torch.randn(3, 1, generator=g)], 1)
        pts = box[0].float() + torch.rand(4000, 3, generator=g) * (box[1] - box[0]).float()
        uvw = torch.addmm(P[:, 3], pts, P[:, :3].T)
        uv = (uvw[:, :2] / uvw[:, 2:]).floor()
        inside = (uvw[:, 2] > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        out = _outside(box, P, W, H, 1e-3)
        assert not (out and bool(inside.any()))
        skipped += out
    assert skipped > 30  # the test does skip boxes


def _net(conf, seed=0):
    torch.manual_seed(seed)
    net = RenderNet(conf).eval()
    with torch.no_grad():
        for m in net.modules():  # non-trivial BN statistics and affine parameters
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
        if conf.get("residual", True):
            net.correction.weight.normal_(0, 0.05)
    return net


def _data(n, H, W, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = (torch.rand(B, 1, H // 8, W // 8, generator=g) > 0.3).float()
    image_mask = F.interpolate(mask, scale_factor=8.0, mode="nearest")
    return {"image": torch.rand(B, 3, H, W, generator=g) * image_mask, "image_mask": image_mask,
            "features": torch.randn(B, n, H // 8, W // 8, generator=g) * mask, "feature_mask": mask,
            "keypoints": torch.rand(B, 9, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])}


def _close(fast, plain):
    for k in ("dense_descriptors", "global_descriptor", "descriptors"):
        ref = plain[k].detach()
        assert fast[k].shape == ref.shape, k
        assert float((fast[k] - ref).abs().max()) <= 1e-5 * float(ref.abs().max()), k


@pytest.mark.parametrize("conf,H,W,B", [
    ({"descriptor_dim": 64, "global_dim": 32}, 96, 128, 2),
    ({"descriptor_dim": 64, "global_dim": 32, "global_head_dim": 16}, 40, 56, 1),  # padded to 64 x 64
    ({"descriptor_dim": 16, "global_dim": 8, "residual": False, "local_dim": 24}, 64, 96, 1),
])
def test_folded_inference_equals_plain_path(conf, H, W, B):
    net = _net(conf)
    data = _data(conf["descriptor_dim"], H, W, B)
    with torch.no_grad():
        fast = net(data)
    assert net._folded_cache is not None  # the folded path ran
    with torch.enable_grad():
        plain = net(data)
    _close(fast, plain)


def test_folded_weights_follow_the_weights():
    conf = {"descriptor_dim": 16, "global_dim": 8}
    net, other = _net(conf, 0), _net(conf, 1)
    data = _data(16, 64, 64, 1)

    def check():
        with torch.no_grad():
            fast = net(data)
        with torch.enable_grad():
            plain = net(data)
        _close(fast, plain)

    check()
    net.load_state_dict(other.state_dict())  # new weights
    check()
    net.train()
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    out = net(data)
    (out["dense_descriptors"].square().mean() + out["global_descriptor"].sum()).backward()
    opt.step()  # weights and (training-mode forward) running statistics change
    net.eval()
    check()
    with torch.no_grad():
        net.bn1.running_mean.add_(0.5)  # an in-place change of a statistic in eval mode
    check()
