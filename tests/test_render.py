"""Projection renderer: self-rendering, occlusion, reprojection, keypoint merging, source selection.

Ground truth comes from the synthetic generator (``build_floor`` / ``render_view`` ray-cast any pose
exactly) and from hand-made planes. Tolerances: a source rendered into its own pose is reproduced
exactly (each pixel's point lands in its own pixel) where the mask is set; keypoints move by less
than 0.5 px (the 3D of a keypoint is its nearest pixel's); in a novel view, the rendered depth and
the keypoints' depths agree with the ray-cast truth (within 5%) for >= 95% of them (the rest are
splatting artefacts at depth edges); 1-pixel cracks are closed so that nothing leaks through a wall.
"""

import numpy as np
import pytest
import torch

from hloc_rendernet.datasets import synthetic
from hloc_rendernet.geometry import make_camera, pose_matrix, project, look_at_rotation
from hloc_rendernet.render import (SourceView, default_conf, feature_grid_size, merge_keypoints, render,
                                   render_batch, select_sources)



# --------------------------------------------------------------------------------------
# Fixtures and helpers
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene():
    return synthetic.build_floor("tiny", 0, "DUC1")


@pytest.fixture(scope="module")
def camera():
    return synthetic.cutout_camera("tiny")  # 160 x 120


def fake_features(xyz, n=8, num_kp=150, seed=0, integer=True):
    """Random dense map (n, h, w) laid out like XFeat's, and keypoints on pixels with 3D."""
    rng = np.random.default_rng(seed)
    H, W = xyz.shape[:2]
    h, w = feature_grid_size(W, H)
    ok = np.flatnonzero(np.isfinite(xyz).all(-1).ravel())
    pick = rng.choice(ok, size=min(num_kp, len(ok)), replace=False)
    kp = np.stack([pick % W, pick // W], -1).astype(np.float32)
    if not integer:
        kp += rng.uniform(-0.45, 0.45, kp.shape).astype(np.float32)
    return {"dense_descriptors": torch.from_numpy(rng.normal(size=(n, h, w)).astype(np.float32)),
            "keypoints": torch.from_numpy(kp),
            "scores": torch.from_numpy(rng.uniform(0.1, 1.0, len(kp)).astype(np.float32)),
            "descriptors": torch.from_numpy(rng.normal(size=(n, len(kp))).astype(np.float32))}


def cutout_source(scene, camera, scan, yaw, pitch=0, seed=0, **kw):
    T = synthetic.cutout_pose(scene.scans[scan][1], yaw, pitch)
    rgb, xyz = synthetic.render_view(scene, camera, T)
    return SourceView.from_arrays(rgb, xyz, camera, T, fake_features(xyz, seed=seed, **kw), name=f"{scan}/{yaw}")


def plane_source(camera, cam_from_world, plane_z, color, kps=(), scores=(), n=4, seed=0):
    """A view of the world plane z = plane_z (its xyz is exact), uniformly coloured."""
    W, H = camera["width"], camera["height"]
    f, cx, cy = camera["params"][:3]
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    v, u = np.mgrid[:H, :W]
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    d = rays @ R  # world directions
    c = -R.T @ t
    lam = (plane_z - c[2]) / d[..., 2]
    xyz = c + lam[..., None] * d
    xyz[lam <= 0] = np.nan
    rgb = np.broadcast_to(np.asarray(color, np.uint8), (H, W, 3)).copy()
    h, w = feature_grid_size(W, H)
    g = torch.Generator().manual_seed(seed)
    feats = {"dense_descriptors": torch.randn(n, h, w, generator=g),
             "keypoints": torch.tensor(kps, dtype=torch.float32).reshape(-1, 2),
             "scores": torch.tensor(scores, dtype=torch.float32).reshape(-1),
             "descriptors": torch.randn(n, len(kps), generator=g)}
    return SourceView.from_arrays(rgb, xyz, camera, cam_from_world, feats, name=f"plane{plane_z}")


def look_pose(center, R):
    return pose_matrix(R, -R @ np.asarray(center, np.float64))


# --------------------------------------------------------------------------------------
# Rendering a view into its own pose
# --------------------------------------------------------------------------------------

def test_self_render_reproduces_source(scene, camera):
    src = cutout_source(scene, camera, 0, 60)
    out = render(camera, src.cam_from_world, [src])
    valid = torch.isfinite(src.xyz).all(-1)
    assert torch.equal(out["image_mask"], valid)
    assert torch.allclose(out["image"][:, valid], src.image[:, valid], atol=1e-6)
    assert (out["image"][:, ~valid] == 0).all()
    assert torch.isinf(out["depth"][~valid]).all() and torch.isfinite(out["depth"][valid]).all()

    # features: every cell whose pixel has 3D comes back unchanged
    H, W = valid.shape
    h, w = feature_grid_size(W, H)
    assert out["features"].shape == (8, h, w) and out["feature_mask"].shape == (h, w)
    fm = out["feature_mask"]
    assert fm.float().mean() > 0.5
    assert torch.allclose(out["features"][:, fm], src.dense[:, fm], atol=1e-6)
    assert (out["features"][:, ~fm] == 0).all()

    # keypoints: all of them, at their own position, with their own descriptors and scores
    assert len(out["keypoints"]) == len(src.keypoints)
    i = out["source_keypoint"]
    assert torch.allclose(out["keypoints"], src.keypoints[i], atol=1e-3)
    assert torch.equal(out["scores"], src.scores[i]) and (out["scores"][:-1] >= out["scores"][1:]).all()
    assert torch.equal(out["descriptors"], src.descriptors[:, i])
    assert (out["source"] == 0).all()
    assert out["points3d"].shape == (len(i), 3) and torch.isfinite(out["points3d"]).all()


def test_self_render_subpixel_keypoints_within_half_pixel(scene, camera):
    src = cutout_source(scene, camera, 1, 0, integer=False)
    out = render(camera, src.cam_from_world, [src])
    i = out["source_keypoint"]
    assert len(i) >= 0.9 * len(src.keypoints)  # a few lose their nearest pixel's 3D (window edges)
    assert (out["keypoints"] - src.keypoints[i]).abs().max() < 0.5
    bil = render(camera, src.cam_from_world, [src], {"keypoint_xyz": "bilinear"})
    err = (bil["keypoints"] - src.keypoints[bil["source_keypoint"]]).norm(dim=-1)
    assert err.median() < 0.05  # exact on planes, off only across depth edges


# --------------------------------------------------------------------------------------
# Geometry in novel views
# --------------------------------------------------------------------------------------

def test_keypoints_reproject_and_match_ground_truth(scene, camera):
    sources = [cutout_source(scene, camera, 0, y, seed=y) for y in (0, 30, 60, 90)]
    T = synthetic.cutout_pose(scene.scans[0][1], 45, 0)
    T[:3, 3] += np.array([0.3, -0.2, 0.1])  # 0.4 m away from the sources
    out = render(camera, T, sources)
    kp, p3 = out["keypoints"].numpy(), out["points3d"].numpy()
    assert len(kp) > 100 and set(out["source"].tolist()) >= {1, 2}
    uv, z = project(p3.astype(np.float64), camera, T)
    assert np.abs(uv - kp).max() < 0.5 and (z > 0).all()

    # each keypoint's 3D point is on the surface the target sees there, not on one behind it
    _, xyz_gt = synthetic.render_view(scene, camera, T)
    R, t = T[:3, :3], T[:3, 3]
    z_gt = (xyz_gt @ R.T + t)[..., 2]
    px = np.round(kp).astype(int)
    rel_kp = np.abs(z - z_gt[px[:, 1], px[:, 0]]) / z  # NaN (window) counts as wrong
    assert np.mean(rel_kp < 0.05) >= 0.95  # measured 0.98

    # the rendered coarse depth agrees with the ray-cast depth where colours were rendered
    m = out["image_mask"].numpy() & np.isfinite(z_gt)
    rel = np.abs(out["depth"].numpy()[m] - z_gt[m]) / z_gt[m]
    assert m.mean() > 0.3 and np.mean(rel < 0.05) >= 0.95  # measured 0.99


def test_point_behind_a_wall_is_occluded():
    cam = make_camera(64, 48, 50.0)
    R_front = look_at_rotation(0, -90)  # looking down (-z): the wall z = 0 from above
    R_back = look_at_rotation(0, 90)    # looking up (+z): the floor z = -2 from below, the other side
    wall = plane_source(cam, look_pose([0, 0, 2], R_front), 0.0, (255, 0, 0), kps=[(32, 24)], scores=[0.5])
    hidden = plane_source(cam, look_pose([0, 0, -4], R_back), -2.0, (0, 255, 0), kps=[(32, 24), (10, 10)],
                          scores=[0.9, 0.8], seed=1)
    target = look_pose([0.1, 0.05, 2.0], R_front)

    alone = render(cam, target, [hidden])  # nothing in front: the hidden plane is seen
    assert alone["image_mask"].float().mean() > 0.2 and len(alone["keypoints"]) == 2
    assert torch.allclose(alone["image"][1][alone["image_mask"]], torch.tensor(1.0))

    out = render(cam, target, [hidden, wall])
    m = out["image_mask"]
    assert m.float().mean() > 0.9
    assert torch.allclose(out["image"][0][m], torch.tensor(1.0)) and (out["image"][1][m] == 0).all()
    assert out["source"].tolist() == [1]  # only the wall's keypoint survives
    assert torch.allclose(out["features"][:, out["feature_mask"]],
                          render(cam, target, [wall])["features"][:, out["feature_mask"]])
    assert torch.allclose(out["depth"][m], torch.tensor(2.0), atol=0.1)


def test_fill_holes_closes_the_dots_of_a_magnified_source_with_its_own_surface():
    cam = make_camera(64, 48, 50.0)
    down, up = look_at_rotation(0, -90), look_at_rotation(0, 90)
    wall = plane_source(cam, look_pose([0, 0, 4.0], down), 0.0, (255, 0, 0))  # seen from 4 m
    behind = plane_source(cam, look_pose([0, 0, -4], up), -2.0, (0, 255, 0), seed=1)
    target = look_pose([0.1, 0.05, 1.5], down)  # 1.5 m from the wall: magnified about 2.7 x

    dots = render(cam, target, [wall])
    assert dots["image_mask"].float().mean() < 0.3  # one pixel per source point: a grid of dots
    filled = render(cam, target, [wall], {"fill_holes": 2})
    assert filled["image_mask"].float().mean() > 0.95
    assert torch.equal(filled["image"][:, dots["image_mask"]], dots["image"][:, dots["image_mask"]])
    assert torch.allclose(filled["image"][0][filled["image_mask"]], torch.tensor(1.0))
    for key in ("depth", "features", "feature_mask", "keypoints"):  # only I_p and its mask change
        assert torch.equal(filled[key], dots[key]), key

    # the plane behind shows through the dots' coarse depth nowhere, and never fills a hole of the wall
    both = render(cam, target, [behind, wall], {"fill_holes": 2})
    m = both["image_mask"]
    assert m.float().mean() > 0.95 and (both["image"][1][m] == 0).all()


# --------------------------------------------------------------------------------------
# Merging keypoints of different sources
# --------------------------------------------------------------------------------------

def test_close_keypoints_of_different_sources_are_merged():
    cam = make_camera(64, 48, 50.0)
    T = look_pose([0, 0, 2], look_at_rotation(0, -90))
    a = plane_source(cam, T, 0.0, (200, 0, 0), kps=[(10, 10), (30, 30), (12, 10)], scores=[0.9, 0.2, 0.1])
    b = plane_source(cam, T, 0.0, (0, 200, 0), kps=[(11, 10), (30.5, 30), (50, 40)], scores=[0.5, 0.8, 0.3], seed=1)
    out = render(cam, T, [a, b], {"keypoint_xyz": "bilinear", "merge_radius": 2.0})
    got = {(int(s), int(k)) for s, k in zip(out["source"], out["source_keypoint"])}
    # a0 beats b0 (1 px); b1 beats a1 (0.5 px); a2 is 1 px from b0, which is dropped, so a2 stays
    assert got == {(0, 0), (1, 1), (1, 2), (0, 2)}
    assert out["scores"].tolist() == pytest.approx([0.9, 0.8, 0.3, 0.1])
    assert torch.allclose(out["keypoints"][1], torch.tensor([30.5, 30.0]), atol=1e-3)
    assert torch.equal(out["descriptors"][:, 1], b.descriptors[:, 1])
    unmerged = render(cam, T, [a, b], {"keypoint_xyz": "bilinear", "merge_radius": 0})
    assert len(unmerged["keypoints"]) == 6
    capped = render(cam, T, [a, b], {"keypoint_xyz": "bilinear", "max_keypoints": 2})
    assert capped["scores"].tolist() == pytest.approx([0.9, 0.8])


def test_merge_keypoints_is_greedy_nms_across_sources():
    g = torch.Generator().manual_seed(0)
    kp = torch.rand(600, 2, generator=g) * torch.tensor([40.0, 30.0])
    groups = torch.randint(0, 3, (600,), generator=g)
    scores = torch.rand(600, generator=g)
    keep = merge_keypoints(kp, scores, groups, 2.0)
    order = np.lexsort((np.arange(600), groups.numpy(), -scores.double().numpy()))
    d = torch.cdist(kp.double(), kp.double()).numpy()
    ref = np.zeros(600, bool)
    for i in order:
        ref[i] = not ((d[i] <= 2.0) & (groups.numpy() != groups[i].item()) & ref).any()
    assert np.array_equal(keep.numpy(), ref) and 0 < ref.sum() < 600


# --------------------------------------------------------------------------------------
# Source selection, batching, devices, errors
# --------------------------------------------------------------------------------------

def test_select_sources_picks_near_overlapping_views():
    fwd, back = look_at_rotation(0, 0), look_at_rotation(180, 0)
    poses = np.stack([look_pose([2, 0, 0], fwd), look_pose([1, 0, 0], fwd), look_pose([0.5, 0, 0], back),
                      look_pose([10, 0, 0], fwd), look_pose([0, 1.5, 0], look_at_rotation(60, 0))])
    target = look_pose([0, 0, 0], fwd)
    assert select_sources(target, poses, k=2).tolist() == [1, 4]  # the opposite view (index 2) does not overlap
    assert select_sources(target, poses, k=2, min_cos=0.9).tolist() == [1, 0]
    assert select_sources(target, torch.from_numpy(poses), k=10, max_distance=5).tolist() == [1, 4, 0]
    assert select_sources(target, poses, k=2, exclude=[1]).tolist() == [4, 0]
    with pytest.raises(ValueError, match="virtual/DUC1/x.jpg"):
        select_sources(target, poses, k=2, max_distance=0.2, target_name="virtual/DUC1/x.jpg")
    with pytest.raises(ValueError, match="no candidate"):
        select_sources(target, np.zeros((0, 4, 4)), k=2)


def test_batched_render_equals_one_by_one(scene, camera):
    s = [cutout_source(scene, camera, i, y, seed=10 * i + y // 30) for i, y in ((0, 0), (0, 30), (1, 0), (1, 330))]
    T0 = synthetic.cutout_pose(scene.scans[0][1], 15, 0)
    T1 = synthetic.cutout_pose(scene.scans[1][1], 10, 0)
    lists = [[s[0], s[1], s[2]], [s[2], s[3]]]
    batched = render_batch([camera, camera], np.stack([T0, T1]), lists)
    for out, T, srcs in zip(batched, (T0, T1), lists):
        ref = render(camera, T, srcs)
        assert out.keys() == ref.keys()
        for k in ref:
            assert torch.equal(out[k], ref[k]), k
        assert ref["image_mask"].any() and len(ref["keypoints"]) > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(scene, camera):
    srcs = [cutout_source(scene, camera, 0, y, seed=y) for y in (0, 30)]
    T = synthetic.cutout_pose(scene.scans[0][1], 15, 0)
    cpu = render(camera, T, srcs)
    gpu = render(camera, T, [s.to("cuda") for s in srcs])
    assert gpu["image"].device.type == "cuda"
    for k in ("image", "features", "depth"):
        assert torch.allclose(gpu[k].cpu(), cpu[k], atol=1e-4, equal_nan=True), k
    assert (gpu["image_mask"].cpu() != cpu["image_mask"]).float().mean() < 1e-3
    assert abs(len(gpu["keypoints"]) - len(cpu["keypoints"])) <= 2


def test_bad_inputs_give_clear_errors(scene, camera):
    src = cutout_source(scene, camera, 0, 0)
    with pytest.raises(ValueError, match="unknown conf keys"):
        render(camera, src.cam_from_world, [src], {"depth_tol": 0.1})
    with pytest.raises(ValueError, match="no source view"):
        render(camera, src.cam_from_world, [])
    with pytest.raises(ValueError, match="does not match the image"):
        SourceView.from_arrays(src.image, src.xyz[:-1], camera, src.cam_from_world,
                               fake_features(src.xyz.numpy()))
    with pytest.raises(KeyError, match="dense=True"):
        SourceView.from_arrays(src.image, src.xyz, camera, src.cam_from_world, {"keypoints": src.keypoints})
    assert set(default_conf) >= {"depth_tolerance", "merge_radius", "max_keypoints", "feature_stride"}


# --------------------------------------------------------------------------------------
# From a dataset view and the real teacher
# --------------------------------------------------------------------------------------

def test_source_from_view_with_xfeat(tiny):
    from hloc_rendernet.datasets.inloc import InLocDataset
    from hloc_rendernet.teachers.xfeat import XFeat

    ds = InLocDataset(tiny)
    view = ds.database_view(ds.database_names()[4])
    xfeat = XFeat({"max_keypoints": 256, "dense": True})
    src = SourceView.from_view(view, xfeat)
    assert src.name == view.name and src.dense.shape[0] == 64 and len(src.keypoints) > 20
    # the sparse descriptors XFeat returned are its dense map sampled at the keypoints
    sampled = SourceView.from_view(view, {k: v for k, v in xfeat_outputs(xfeat, src).items() if k != "descriptors"})
    assert torch.allclose(sampled.sparse_descriptors(), src.descriptors, atol=1e-4)

    out = render(view.camera, view.cam_from_world, [src])
    m = out["image_mask"]
    assert m.float().mean() > 0.5
    assert (out["image"][:, m] - src.image[:, m]).abs().max() < 1e-6
    i = out["source_keypoint"]
    assert len(i) >= 0.8 * len(src.keypoints)
    assert (out["keypoints"] - src.keypoints[i]).abs().max() < 0.5
    assert torch.allclose(out["descriptors"], src.descriptors[:, i])


def xfeat_outputs(xfeat, src):
    with torch.no_grad():
        return xfeat({"image": src.image[None]})


def test_min_filter_equals_min_pool():
    from hloc_rendernet.render import _min_filter
    g = torch.Generator().manual_seed(0)
    for r in (1, 2, 3):
        x = torch.rand(2, 1, 23, 31, generator=g)
        x[x < 0.5] = float("inf")
        expected = -torch.nn.functional.max_pool2d(-x, 2 * r + 1, stride=1, padding=r)
        assert torch.equal(_min_filter(x, r), expected)
