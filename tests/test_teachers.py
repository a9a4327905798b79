"""Teacher models: XFeat outputs and conventions, dense sampling, global models, matchers."""

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from hloc_rendernet.extract_features import resize_image
from hloc_rendernet.teachers import MODELS, get_model
from hloc_rendernet.teachers.global_descriptors import GeM, GlobalModel, gem, kmeans, vlad
from hloc_rendernet.teachers.local_teachers import (LocalTeacher, descriptor_head, local_teacher,
                                                   sample_superpoint_descriptors, teacher_of_dim)
from hloc_rendernet.teachers.matchers import LighterGlue, NearestNeighbor
from hloc_rendernet.teachers.xfeat import XFeat, network_size, sample_dense_descriptors


# maps pixels (hloc convention) of the source crop to the warped copy
HOMOGRAPHY = np.array([[0.92, 0.06, 14.0], [-0.05, 0.95, 9.0], [1.2e-4, -6e-5, 1.0]])


def rgb(name):
    im = getattr(data, name)()
    if im.dtype != np.uint8:
        im = (im.astype(np.float64) / im.max() * 255).astype(np.uint8)
    if im.ndim == 2:
        im = np.stack([im] * 3, -1)
    return np.ascontiguousarray(im[..., :3])


def tensor(im):
    return torch.from_numpy(im.astype(np.float32) / 255).permute(2, 0, 1)[None]


def crop(name, size=(320, 240)):
    return cv2.resize(rgb(name), size, interpolation=cv2.INTER_AREA)


def warp(im, H=HOMOGRAPHY):
    return cv2.warpPerspective(im, H, im.shape[1::-1], flags=cv2.INTER_LINEAR)


@pytest.fixture(scope="module")
def xfeat():
    return XFeat({"max_keypoints": 1024, "dense": True})


def test_get_model_resolves_names():
    assert get_model("xfeat") is XFeat
    assert get_model("nearest_neighbor") is NearestNeighbor
    assert get_model("matchers.LighterGlue") is LighterGlue
    assert get_model("gem") is GeM
    assert set(MODELS) >= {"xfeat", "nearest_neighbor", "lighterglue", "gem", "vlad"}
    with pytest.raises(ValueError, match="defines 3 models"):
        get_model("matchers")
    with pytest.raises(ValueError, match="Unknown teacher model"):
        get_model("superpointt")


def test_base_model_checks_conf_and_inputs():
    with pytest.raises(ValueError, match="unknown conf keys"):
        NearestNeighbor({"do_mutual_chek": False})
    with pytest.raises(KeyError, match="descriptors0"):
        NearestNeighbor()({"descriptors1": torch.zeros(1, 64, 3)})
    assert NearestNeighbor({"name": "nearest_neighbor"}).conf["do_mutual_check"] is True


def test_xfeat_outputs_shapes_dtypes(xfeat):
    image = tensor(rgb("astronaut")[:250, :330])  # not multiples of 32: the network sees 224 x 320
    pred = xfeat({"image": image})
    n = pred["keypoints"].shape[1]
    assert 100 < n <= 1024
    assert pred["keypoints"].shape == (1, n, 2) and pred["keypoints"].dtype == torch.float32
    assert pred["scores"].shape == (1, n) and pred["descriptors"].shape == (1, 64, n)
    assert torch.all(pred["scores"][0, :-1] >= pred["scores"][0, 1:]) and torch.all(pred["scores"] > 0)
    assert torch.allclose(pred["descriptors"].norm(dim=1), torch.ones(1, n), atol=1e-5)
    kp = pred["keypoints"][0]
    assert kp.min() >= 0 and kp[:, 0].max() <= 329 and kp[:, 1].max() <= 249
    assert network_size(250, 330) == (224, 320)
    assert pred["dense_descriptors"].shape == (1, 64, 28, 40)
    norms = pred["dense_descriptors"].norm(dim=1)
    assert not torch.allclose(norms, torch.ones_like(norms), atol=1e-3)  # raw, as the network makes it
    unit = XFeat({"max_keypoints": 1024, "dense": True, "normalize_dense": True})({"image": image})
    assert torch.allclose(unit["dense_descriptors"].norm(dim=1), torch.ones(1, 28, 40), atol=1e-5)
    assert torch.allclose(unit["dense_descriptors"], torch.nn.functional.normalize(pred["dense_descriptors"], dim=1))
    assert "dense_descriptors" not in XFeat({"max_keypoints": 64})({"image": image})


def test_xfeat_equals_kornia_detect_and_compute(xfeat):
    """Same keypoints (kornia's documented pixel-centre convention), scores and descriptors as kornia."""
    image = tensor(rgb("coffee")[:250, :330])
    pred = xfeat({"image": image})
    ref = xfeat.model.detectAndCompute(image, top_k=1024)[0]
    assert torch.equal(pred["keypoints"][0], ref["keypoints"])
    assert torch.allclose(pred["scores"][0], ref["scores"])
    assert torch.allclose(pred["descriptors"][0].T, ref["descriptors"], atol=1e-6)


def test_xfeat_keypoints_follow_hloc_pixel_convention(xfeat):
    """Detections at half resolution map back with (kp + 0.5) * 2 - 0.5 without bias; kp * 2 is biased."""
    offsets = {"hloc": [], "corner": []}
    for name in ("astronaut", "coffee", "chelsea", "rocket"):
        im = rgb(name)
        H, W = im.shape[0] // 64 * 64, im.shape[1] // 64 * 64
        im = im[:H, :W]
        full = xfeat({"image": tensor(im)})["keypoints"][0].numpy()
        small = resize_image(im.astype(np.float32), (W // 2, H // 2), "cv2_area")
        kp = xfeat({"image": tensor(small)})["keypoints"][0].numpy()
        for rule, mapped in (("hloc", (kp + 0.5) * 2 - 0.5), ("corner", kp * 2)):
            d = np.linalg.norm(mapped[:, None] - full[None], axis=-1)
            j = d.argmin(1)
            ok = d[np.arange(len(j)), j] < 1.5
            offsets[rule].append(full[j[ok]] - mapped[ok])
    bias = {k: np.linalg.norm(np.concatenate(v).mean(0)) for k, v in offsets.items()}
    assert bias["hloc"] < 0.15 and bias["hloc"] < bias["corner"], bias


def test_dense_sampling_reproduces_sparse_descriptors(xfeat):
    images = torch.cat([tensor(rgb("astronaut")[:250, :330]), tensor(rgb("coffee")[:250, :330])])
    pred = xfeat({"image": images})
    valid = pred["scores"] > 0
    for dense in (pred["dense_descriptors"], torch.nn.functional.normalize(pred["dense_descriptors"], dim=1)):
        sampled = xfeat.sample_descriptors(dense, pred["keypoints"], (330, 250))
        assert sampled.shape == pred["descriptors"].shape
        err = (sampled - pred["descriptors"]).abs().amax(1)[valid]
        assert err.max() < 1e-4
    # a batch of one per image gives the same as the batch (padding aside)
    one = xfeat({"image": images[1:]})
    n = one["keypoints"].shape[1]
    assert torch.allclose(one["keypoints"][0], pred["keypoints"][1, :n])
    assert not valid[1, n:].any() and torch.all(pred["scores"][1, n:] == 0)
    # sizes as (B, 2), keypoints anywhere: unit norm
    kp = torch.rand(2, 50, 2) * torch.tensor([329.0, 249.0])
    s = sample_dense_descriptors(pred["dense_descriptors"], kp, torch.tensor([[330, 250], [330, 250]]))
    assert torch.allclose(s.norm(dim=1), torch.ones(2, 50), atol=1e-5)


def test_kmeans_and_vlad_basics():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 8))
    c1, c2 = kmeans(x, 6, seed=1), kmeans(x, 6, seed=1)
    assert np.array_equal(c1, c2) and c1.shape == (6, 8)
    assert not np.array_equal(c1, kmeans(x, 6, seed=2))
    with pytest.raises(ValueError, match="at least 6"):
        kmeans(x[:5], 6)
    v = vlad(x.T, c1)
    assert v.shape == (48,) and np.isclose(np.linalg.norm(v), 1)
    assert np.allclose(vlad(np.concatenate([x.T, np.zeros((8, 3))], 1), c1), v)  # zero padding is ignored
    g = gem(torch.randn(2, 8, 5, 7))
    assert g.shape == (2, 8) and torch.allclose(g.norm(dim=1), torch.ones(2))


DB = ["astronaut", "coffee", "chelsea", "rocket", "camera", "immunohistochemistry", "brick", "moon", "coins",
      "clock", "hubble_deep_field", "retina", "grass", "gravel", "horse", "page"]
QUERIES = ["astronaut", "coffee", "rocket"]


@pytest.fixture(scope="module")
def retrieval_inputs(xfeat):
    db = [xfeat({"image": tensor(crop(n))}) for n in DB]
    queries = [xfeat({"image": tensor(warp(crop(n)))}) for n in QUERIES]
    pick = {"gem": lambda p: p["dense_descriptors"][0].numpy(), "vlad": lambda p: p["descriptors"][0].numpy()}
    return {k: ([f(p) for p in db], [f(p) for p in queries]) for k, f in pick.items()}


@pytest.mark.parametrize("kind", ["gem", "vlad"])
def test_global_model_fit_apply_deterministic_and_retrieves(kind, retrieval_inputs, tmp_path):
    db, queries = retrieval_inputs[kind]
    conf = {"name": kind, "pca_dim": 8}
    if kind == "vlad":
        conf["num_words"] = 16
    model = GlobalModel(conf).fit(db)
    again = GlobalModel(conf).fit(db)
    assert np.array_equal(model.projection, again.projection) and np.array_equal(model.mean, again.mean)
    if kind == "vlad":
        assert np.array_equal(model.codebook, again.codebook) and model.codebook.shape == (16, 64)
    loaded = GlobalModel.load(model.save(tmp_path / f"{kind}.npz"))
    assert loaded.conf == model.conf and loaded.dim == model.dim == 8
    d_db, d_q = model(db), model(queries)
    assert d_db.shape == (len(DB), 8) and d_db.dtype == np.float32
    assert np.allclose(np.linalg.norm(d_q, axis=1), 1, atol=1e-5)
    assert np.array_equal(loaded(queries), d_q)
    ranks = np.argsort(-(d_q @ d_db.T), axis=1)
    assert [DB[r[0]] for r in ranks] == QUERIES


def test_global_model_errors(tmp_path):
    with pytest.raises(ValueError, match="Unknown global model"):
        GlobalModel({"name": "netvlad"})
    with pytest.raises(ValueError, match="global model .gem.: unknown conf keys"):
        GlobalModel({"name": "gem", "num_words": 3})
    with pytest.raises(RuntimeError, match="not fitted"):
        GlobalModel({"name": "gem"}).transform(np.zeros((1, 64)))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz at all")
    with pytest.raises(ValueError, match="bad.npz"):
        GlobalModel.load(bad)
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        GlobalModel.load(tmp_path / "missing.npz")


@pytest.fixture(scope="module")
def warped_pair(xfeat):
    im0 = crop("astronaut")
    f0, f1 = xfeat({"image": tensor(im0)}), xfeat({"image": tensor(warp(im0))})
    size = torch.tensor([[320, 240]])
    return {"keypoints0": f0["keypoints"], "keypoints1": f1["keypoints"], "descriptors0": f0["descriptors"],
            "descriptors1": f1["descriptors"], "scores0": f0["scores"], "scores1": f1["scores"],
            "image_size0": size, "image_size1": size}


def inlier_ratio(data, pred, H=HOMOGRAPHY, thresh=3.0):
    m0 = pred["matches0"][0]
    valid = m0 >= 0
    k0 = data["keypoints0"][0][valid].numpy().astype(np.float64)
    k1 = data["keypoints1"][0][m0[valid]].numpy()
    err = np.linalg.norm(cv2.perspectiveTransform(k0[None], H)[0] - k1, axis=1)
    return int(valid.sum()), float((err < thresh).mean())


@pytest.mark.parametrize("Model", [NearestNeighbor, LighterGlue])
def test_matchers_agree_with_homography(Model, warped_pair):
    pred = Model()(warped_pair)
    n0 = warped_pair["keypoints0"].shape[1]
    assert pred["matches0"].shape == (1, n0) and pred["matching_scores0"].shape == (1, n0)
    assert pred["matches0"].dtype == torch.long
    num, ratio = inlier_ratio(warped_pair, pred)
    assert num > 150 and ratio > 0.8, (num, ratio)
    m0 = pred["matches0"][0]
    assert len(set(m0[m0 >= 0].tolist())) == int((m0 >= 0).sum())  # one-to-one
    scores = pred["matching_scores0"][0]
    assert torch.all(scores[m0 < 0] == 0) and torch.all(scores[m0 >= 0] > 0) and torch.all(scores <= 1)


def test_nearest_neighbor_options_and_empty(warped_pair):
    base = (NearestNeighbor()(warped_pair)["matches0"] >= 0).sum()
    ratio = (NearestNeighbor({"ratio_threshold": 0.8})(warped_pair)["matches0"] >= 0).sum()
    dist = (NearestNeighbor({"distance_threshold": 0.5})(warped_pair)["matches0"] >= 0).sum()
    loose = (NearestNeighbor({"do_mutual_check": False})(warped_pair)["matches0"] >= 0).sum()
    assert ratio < base and dist < base and loose > base
    empty = {**warped_pair, "descriptors1": torch.zeros(1, 64, 0), "keypoints1": torch.zeros(1, 0, 2)}
    for Model in (NearestNeighbor, LighterGlue):
        pred = Model()(empty)
        assert torch.all(pred["matches0"] == -1) and pred["matches0"].shape[1] == warped_pair["keypoints0"].shape[1]


def test_lighterglue_takes_image_or_image_size(warped_pair):
    model = LighterGlue()
    by_size = model(warped_pair)
    by_image = model({**{k: v for k, v in warped_pair.items() if not k.startswith("image_size")},
                      "image0": torch.empty(1, 1, 240, 320), "image1": torch.empty(1, 1, 240, 320)})
    assert torch.equal(by_size["matches0"], by_image["matches0"])
    with pytest.raises(KeyError, match="image_size1"):
        model({k: v for k, v in warped_pair.items() if k != "image_size1"})


@pytest.mark.parametrize("kind", ["gem", "vlad"])
def test_global_teacher_models_apply_a_fitted_model(kind, retrieval_inputs, tmp_path):
    db, _ = retrieval_inputs[kind]
    conf = {"name": kind, "pca_dim": 8, **({"num_words": 16} if kind == "vlad" else {})}
    model = GlobalModel(conf).fit(db)
    path = model.save(tmp_path / "model.npz")
    teacher = get_model(kind)({"model_path": str(path), "xfeat": {"max_keypoints": 1024}})
    images = torch.cat([tensor(crop("astronaut")), tensor(crop("rocket"))])
    out = teacher({"image": images})["global_descriptor"]
    assert out.shape == (2, 8)
    assert np.allclose(out.numpy(), model([db[DB.index("astronaut")], db[DB.index("rocket")]]), atol=1e-5)
    with pytest.raises(ValueError, match="model_path"):
        get_model(kind)({})
    other = "vlad" if kind == "gem" else "gem"
    with pytest.raises(ValueError, match=f"not '{other}'"):
        get_model(other)({"model_path": str(path)})


def test_xfeat_spec_describes_xfeat(xfeat):
    """The local-teacher interface's XFeat entry is what XFeat does: its dense map's size and dimension, its
    sampler (the one that reproduces its sparse descriptors), its descriptor head."""
    spec = local_teacher("xfeat")
    assert spec.sampler is sample_dense_descriptors and spec.network_size is network_size
    image = torch.rand(1, 3, 150, 200, generator=torch.Generator().manual_seed(0))
    pred = xfeat({"image": image})  # the fixture's XFeat writes its dense map
    assert tuple(pred["dense_descriptors"].shape[1:]) == (spec.descriptor_dim, *spec.map_size(150, 200))
    assert descriptor_head(xfeat, spec) is xfeat.net.block_fusion[2]
    assert local_teacher("superpoint_inloc") is local_teacher("superpoint")
    assert teacher_of_dim(64) == "xfeat" and teacher_of_dim(256) == "superpoint" and teacher_of_dim(128) == "aliked-n16"
    assert teacher_of_dim(96) is None
    with pytest.raises(ValueError, match="unknown local teacher 'sift'.*xfeat"):
        local_teacher("sift")
    with pytest.raises(TypeError, match="descriptor head"):
        descriptor_head(torch.nn.Sequential(torch.nn.Conv2d(64, 32, 1)), LocalTeacher(
            "x", 64, 8, network_size, sample_dense_descriptors, "", head="0"))


@pytest.mark.parametrize("fix_sampling", [False, True])
def test_superpoint_sampler_follows_superpoint_cell_positions(fix_sampling):
    """SuperPoint's sampler against its published definition: the original maps pixel x to the normalised
    coordinate ((x - s/2 + 0.5) / (w s - s/2 - 0.5)) * 2 - 1 with align_corners=True, hloc's fix_sampling to
    ((x + 0.5) / (w s)) * 2 - 1 with align_corners=False; and at a cell's own pixel position the descriptor is the
    cell's (normalised)."""
    g = torch.Generator().manual_seed(0)
    dense = torch.randn(2, 256, 6, 9, generator=g)  # a 72 x 48 input
    kp = torch.rand(2, 50, 2, generator=g) * torch.tensor([71.0, 47.0])
    got = sample_superpoint_descriptors(dense, kp, (72, 48), fix_sampling=fix_sampling)
    s, w, h = 8, 9, 6
    if fix_sampling:
        norm = (kp + 0.5) / torch.tensor([w * s, h * s]) * 2 - 1
    else:
        norm = (kp - s / 2 + 0.5) / torch.tensor([w * s - s / 2 - 0.5, h * s - s / 2 - 0.5]) * 2 - 1
    ref = torch.nn.functional.grid_sample(dense, norm[:, None], mode="bilinear", align_corners=not fix_sampling)
    ref = torch.nn.functional.normalize(ref[:, :, 0], dim=1)
    assert got.shape == (2, 256, 50)
    assert torch.allclose(got, ref, atol=1e-5)
    # cell (2, 4) (row, column) at its pixel position
    x, y = (4 * (w * s - s / 2 - 0.5) / (w - 1) + 3.5, 2 * (h * s - s / 2 - 0.5) / (h - 1) + 3.5) \
        if not fix_sampling else (4 * s + 3.5, 2 * s + 3.5)
    one = sample_superpoint_descriptors(dense, torch.tensor([[[x, y]]] * 2), (72, 48), fix_sampling=fix_sampling)
    assert torch.allclose(one[..., 0], torch.nn.functional.normalize(dense[:, :, 2, 4], dim=1), atol=1e-5)
    assert local_teacher("superpoint").map_size(48, 72) == (6, 9)
