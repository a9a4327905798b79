"""bench/bench_revision.py on the `tiny` preset: it runs, and an untrained residual RenderNet_L returns the
projected descriptors (so the benchmark's RenderNet_L and projected paths sample the same positions)."""

import numpy as np
import pytest
import torch

from bench import bench_revision as R
from hloc_rendernet.rendernet import load_checkpoint
from hloc_rendernet.teachers.xfeat import sample_dense_descriptors

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _full_support(kp: np.ndarray, mask: np.ndarray, size) -> np.ndarray:
    """Keypoints whose 4 x 4 bicubic taps in the (h, w) map (XFeat's sampler) all lie on mask cells."""
    h, w = mask.shape
    W, H = size
    xy = (kp + 0.5) * np.array([8 * w / W, 8 * h / H]) - 0.5  # pixels of the network input (8w, 8h)
    uv = xy * np.array([w / (8 * w - 1), h / (8 * h - 1)]) - 0.5  # kornia's InterpolateSparse2d convention
    base = np.floor(uv).astype(int)
    ok = np.ones(len(kp), bool)
    for dy in range(-1, 3):
        for dx in range(-1, 3):
            x, y = base[:, 0] + dx, base[:, 1] + dy
            inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            ok &= inside & mask[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)]
    return ok


def _median_delta(k: dict, shift=(0.0, 0.0)) -> float:
    kp = torch.from_numpy(k["keypoints"]) + torch.tensor(shift, dtype=torch.float32)
    d = sample_dense_descriptors(torch.from_numpy(k["features"])[None].float(), kp[None], k["size"])[0].numpy()
    return float(np.median(1 - (d * k["descriptors"][R.PROJECTED]).sum(0)))


def test_untrained_residual_rendernet_equals_projected(env):
    ckpt = env["ckpt"]  # untrained, RenderNet's default residual L: L = F_p where F_p exists
    assert load_checkpoint(ckpt)["model_conf"]["residual"]
    res = R.main(None, env["clean"] / "feats.h5", [ckpt], ["untrained"], env["clean"] / "global-feats.h5",
                 dataset=env["dataset"], names=env["db"], val_frame_every=4, max_targets=4, keep_descriptors=True,
                 conf={"local_descriptors": "keypoint_residual"})
    assert len(res["targets"]) == 4 and res["keypoints_per_view"] > 10
    assert set(res["targets"]) <= set(R.heldout_targets(env["db"], 4))
    assert all(name not in v["sources"] for v in res["per_view"] for name in [v["name"]])  # never the target
    rows = {r["method"]: r for r in res["local"]}
    assert set(rows) == {R.TEACHER, R.PROJECTED, R.PROJECTED_MAP, "untrained"}
    assert rows[R.TEACHER]["cos_mean"] == pytest.approx(0, abs=1e-4)
    assert rows[R.TEACHER]["correct_per_view"] > 0
    # the checkpoint's teachers (xfeat, vlad) and dimension match the database's: the global part is compared
    assert [g["method"] for g in res["global"]] == [R.PROJECTED_GLOBAL, "untrained",
                                                    R.REVISED_GLOBAL.format("untrained")] and not res["global_skipped"]
    assert all(1 <= g["rank_median"] <= g["database"] for g in res["global"])
    print(R.format_tables(res))

    full = []
    for name, k in res["descriptors"].items():
        d = k["descriptors"]
        ok = _full_support(k["keypoints"], k["feature_mask"], k["size"])
        full.append(ok.sum())
        # (b) RenderNet_L through virtual_sources' Describer (local_descriptors 'keypoint_residual': the
        # projected descriptor plus the network's change of F_p at the keypoint) == the projected descriptors,
        # exactly, wherever the sampler reads only cells where something projects
        np.testing.assert_allclose(d["untrained"][:, ok], d[R.PROJECTED][:, ok], atol=1e-5)
        # (a) the projected sparse descriptors agree with (b) best at the very keypoint positions: a sampling path
        # shifted by a few pixels (or a cell) would agree worse
        delta = float(np.median(1 - (d["untrained"] * d[R.PROJECTED]).sum(0)))
        assert delta < 0.15, (name, delta)
        assert _median_delta(k) <= min(_median_delta(k, s) for s in ((4, 0), (-4, 0), (0, 4), (0, -4))) + 1e-3
    # the exact comparison is not vacuous (keypoints sit on depth edges, where F_p often has holes nearby)
    assert sum(full) >= 50, full
    assert rows["untrained"]["cos_median"] == pytest.approx(rows[R.PROJECTED]["cos_median"], abs=0.05)


def test_untrained_rendernet_equals_projected_everywhere_in_the_correction_form(env):
    # 'keypoint_correction' reads L only where F_p exists: no synthesised cell reaches a keypoint near a hole
    kwargs = dict(dataset=env["dataset"], names=env["db"], val_frame_every=4, max_targets=4, keep_descriptors=True)
    res = R.main(None, env["clean"] / "feats.h5", [env["ckpt"]], ["untrained"], env["clean"] / "global-feats.h5",
                 conf={"local_descriptors": "keypoint_correction"}, **kwargs)
    assert res["local_descriptors"] == "keypoint_correction"
    near_holes = 0
    for k in res["descriptors"].values():
        d = k["descriptors"]
        np.testing.assert_allclose(d["untrained"], d[R.PROJECTED], atol=1e-5)
        near_holes += int((~_full_support(k["keypoints"], k["feature_mask"], k["size"])).sum())
    assert near_holes > 0  # keypoints whose residual form the head's cells would move
    rows = {r["method"]: r for r in res["local"]}
    assert rows["untrained"]["correct_per_view"] == pytest.approx(rows[R.PROJECTED]["correct_per_view"])
    # the global teacher (VLAD) over those same descriptors: the projected row's cosines and ranks
    glob = {g["method"]: g for g in res["global"]}
    revised, projected = glob[R.REVISED_GLOBAL.format("untrained")], glob[R.PROJECTED_GLOBAL]
    assert revised["cos_mean"] == pytest.approx(projected["cos_mean"], abs=1e-4)
    assert revised["rank_median"] == projected["rank_median"] and revised["views"] == projected["views"] == 4
