"""extract_features' reduced JPEG decoding (``reduced_decode``): the same sizes and orientation as the exact
path, and XFeat's keypoints within the tolerance measured on the tiny preset's 4032 x 3024 queries.

Measured with the default margin 3 (keypoints with a counterpart within 1 px of the resized image, both ways;
resized images' max / mean abs difference in grey levels):
- tiny seed 0, 4 queries: 94.1-98.0 % at resize_max 320 (f = 4; 2.1 / 0.14), 97.1-97.5 % at 480 (f = 2; 0.8 / 0.04),
  95.7-97.6 % at 640 (f = 2; 0.9 / 0.05);
- demo seed 0, 20 queries: 94.5-98.2 % at 480 (f = 2; 1.2 / 0.06), 94.1-98.0 % at 640 (f = 2; 1.5 / 0.08).
Matched descriptors' mean cosine >= 0.9999 per query. Rounding the exact resize to whole grey levels moves more
keypoints (at least 89 %, on average 92-96 %, within 1 px).
"""

import cv2
import h5py
import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial import cKDTree

from hloc_rendernet import extract_features as ef
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.teachers import get_model

EXACT = {"reduced_decode": False}


@pytest.fixture(scope="module")
def tiny(tiny_dataset_of):
    return tiny_dataset_of(0)


@pytest.fixture(scope="module")
def queries(tiny):
    names = InLocDataset(tiny).query_names()
    return [next(n for n in names if b in n) for b in ("DUC1", "DUC2")]  # one per building


def test_reduction_factor_leaves_the_margin():
    assert ef.DEFAULT_PREPROCESSING["reduced_decode_margin"] == 3  # the margin the tolerance below was measured at
    assert ef.reduction_factor((4032, 3024), (640, 480), margin=3) == 2  # 2016 x 1512 >= 3 x 640 x 480
    assert ef.reduction_factor((4032, 3024), (640, 480), margin=1) == 4
    assert ef.reduction_factor((4032, 3024), (480, 360), margin=3) == 2
    assert ef.reduction_factor((4032, 3024), (480, 360), margin=2) == 4
    assert ef.reduction_factor((4032, 3024), (320, 240), margin=3) == 4
    assert ef.reduction_factor((4032, 3024), (1024, 768), margin=3) == 1  # the exact path
    assert ef.reduction_factor((4032, 3024), (504, 378), margin=1) == 8  # exactly the target
    assert ef.reduction_factor((4040, 3020), (500, 374), margin=1) == 4  # 8 does not divide 3020
    assert ef.reduction_factor((1003, 757), (100, 75), margin=3) == 1  # odd sides: the exact path
    with pytest.raises(ValueError, match="margin must be >= 1"):
        ef.reduction_factor((4032, 3024), (640, 480), margin=0.5)


def _jpeg(path, width, height, orientation=None):
    """A smooth JPEG (random 40 x 30 colours upsampled, like the synthetic queries), with an EXIF orientation."""
    rng = np.random.default_rng(0)
    smooth = cv2.resize(rng.integers(0, 256, (30, 40, 3)).astype(np.uint8), (width, height),
                        interpolation=cv2.INTER_LINEAR)
    exif = Image.Exif()
    if orientation:
        exif[0x0112] = orientation
    Image.fromarray(smooth).save(path, exif=exif, quality=92)
    return path


@pytest.mark.parametrize("grayscale", [False, True])
def test_sizes_and_orientation_are_the_exact_paths(tmp_path, grayscale):
    """The stored (EXIF-ignored) size from the header, the same orientation and content (f = 2 here)."""
    for width, height, orientation in ((800, 600, 6), (1000, 750, None)):
        path = _jpeg(tmp_path / f"{width}.jpg", width, height, orientation)
        pre = {"resize_max": 100, "grayscale": grayscale}
        exact, fast = ef.load_image(path, {**pre, **EXACT}), ef.load_image(path, pre)
        assert ef.reduction_factor((width, height), ef.resized_size((width, height), {**ef.DEFAULT_PREPROCESSING,
                                                                                      **pre}), 3) == 2
        assert fast["original_size"].tolist() == exact["original_size"].tolist() == [width, height]
        assert fast["original_size"].dtype == np.int64
        channels = 1 if grayscale else 3
        assert fast["image"].shape == exact["image"].shape == (channels, round(100 * height / width), 100)
        diff = np.abs(fast["image"] - exact["image"])  # same orientation, same content
        assert diff.mean() < 1 / 255 and diff.max() < 8 / 255
        assert np.abs(exact["image"][:, ::-1] - exact["image"]).mean() > 10 / 255  # a flip would show


def test_exact_path_where_no_reduction_applies(tmp_path):
    """PNGs, images not downscaled and reductions of 1 are read as before, bit for bit."""
    jpg = _jpeg(tmp_path / "a.jpg", 320, 240)
    png = tmp_path / "a.png"
    Image.open(jpg).save(png)
    odd = _jpeg(tmp_path / "odd.jpg", 1003, 757)  # no f divides its sides
    for path, pre in ((png, {"resize_max": 80}), (jpg, {"resize_max": 320}), (jpg, {"resize_max": 200}),
                      (jpg, {"resize_max": None}), (odd, {"resize_max": 100})):
        exact, fast = ef.load_image(path, {**pre, **EXACT}), ef.load_image(path, pre)
        assert np.array_equal(exact["image"], fast["image"]), (path, pre)
        assert np.array_equal(exact["original_size"], fast["original_size"])


def _share_within(a: np.ndarray, b: np.ndarray, radius: float = 1.0) -> float:
    """Share of keypoints a (N, 2) with a keypoint of b within radius (both ways, the smaller share)."""
    return min((cKDTree(b).query(a)[0] <= radius).mean(), (cKDTree(a).query(b)[0] <= radius).mean())


def test_query_features_within_the_measured_tolerance(tiny, queries, tmp_path, one_torch_thread):
    """extract_features.main at the tiny setting (320, f = 4): the same image_size and uncertainty, the
    keypoints (back in the resized image's pixels) within 1 px for >= 90 % (measured 95.6 and 98.0 % on these)."""
    conf = ef.with_resize_max(ef.confs["xfeat"], 320)
    exact_conf = {**conf, "preprocessing": {**conf["preprocessing"], **EXACT}}
    paths = {k: ef.main(c, tiny, feature_path=tmp_path / f"{k}.h5", image_list=queries, as_half=False)
             for k, c in (("exact", exact_conf), ("fast", conf))}
    with h5py.File(paths["exact"], "r") as fe, h5py.File(paths["fast"], "r") as ff:
        for name in queries:
            e, f = fe[name], ff[name]
            assert e["image_size"][()].tolist() == f["image_size"][()].tolist() == [4032, 3024]
            assert e["keypoints"].attrs["uncertainty"] == f["keypoints"].attrs["uncertainty"]
            scale = 320 / 4032
            ke, kf = ((g["keypoints"][()] + 0.5) * scale - 0.5 for g in (e, f))
            assert _share_within(ke, kf) >= 0.9, name
            j = cKDTree(kf).query(ke)[1]
            near = np.linalg.norm(ke - kf[j], axis=1) <= 1
            cos = (e["descriptors"][()][:, near] * f["descriptors"][()][:, j[near]]).sum(0)
            assert cos.mean() >= 0.999, name


def test_benchmark_resize_within_the_measured_tolerance(tiny, queries, one_torch_thread):
    """At the benchmark preset's resize (640, f = 2): images within a few grey levels, keypoints within 1 px
    for >= 93 % (measured 97.3 and 97.6 % on these; max / mean difference 0.9 / 0.05 grey levels)."""
    model = get_model("xfeat")(ef.confs["xfeat"]["model"]).eval()
    for name in queries:
        data = [ef.load_image(tiny / name, {"resize_max": 640, **pre}) for pre in (EXACT, {})]
        diff = np.abs(data[0]["image"] - data[1]["image"]) * 255
        assert diff.max() <= 3 and diff.mean() <= 0.2, (name, diff.max(), diff.mean())
        with torch.no_grad():
            kps = [model({"image": torch.from_numpy(d["image"])[None]})["keypoints"][0].numpy() for d in data]
        assert _share_within(*kps) >= 0.93, name
