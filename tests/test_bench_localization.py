"""bench_localization and bench_ransac_noise on a tiny ablation folder (untrained RenderNet, few virtual views)."""

import json

import numpy as np
import pytest
import torch

from bench import bench_localization as BL
from bench import bench_ransac_noise as BN
from hloc_rendernet import provenance
from hloc_rendernet.datasets.inloc import parse_cutout_name
from hloc_rendernet.io import write_poses
from hloc_rendernet.rendernet import RenderNet, save_checkpoint
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from pipelines import rendernet as pipeline

from conftest import TruePoses
from test_build_virtual_db import TEACHERS

pytestmark = pytest.mark.usefixtures("one_torch_thread")
PV_ROW = "Baseline (per-view hypotheses)"


class LevelCutouts(TruePoses):
    """The level cutouts only, with the generator's exact poses: the pipeline's steps in seconds, not minutes."""

    def database_names(self, floors=None):
        return [n for n in super().database_names(floors) if parse_cutout_name(n).pitch == 0]


@pytest.fixture(scope="module")
def ablation(tmp_path_factory, tiny):
    """An ablation folder as pipelines.rendernet writes it: baseline files, then the VA + PR row."""
    root = tmp_path_factory.mktemp("bench-loc")
    ds_dir = tiny
    out = root / "out"
    dataset = LevelCutouts(ds_dir, cache_dir=out)
    files = pipeline.database_files(dataset, out, num_retrieved=3, resize_max=320)
    torch.manual_seed(0)
    net = RenderNet({"descriptor_dim": 64, "global_dim": GlobalModel.load(files["global_model"]).dim})
    ckpt = save_checkpoint(root / "rn.pt", net, {"model": net.conf}, TEACHERS)
    few = {"directions": ["front"], "yaws": [0, 120, 240], "floors": {}}
    pipeline.run_row(dataset, files, out, BL.PR_ROW, {"finetune": ckpt}, gt=None,
                     refine_conf={"render_max_size": 160}, virtual_conf=few)
    return {"out": out, "ds": ds_dir, "dataset": dataset, "ckpt": ckpt, "virtual_conf": few}


@pytest.mark.slow
def test_table_has_the_three_configurations_with_positive_times(ablation, tmp_path):
    res = BL.main(ablation["out"], ablation["ds"], num_queries=1, checkpoint=ablation["ckpt"],
                  json_path=tmp_path / "bench.json", dataset=ablation["dataset"])
    for row in BL.CONFIGS:
        assert f"| {row} |" in res["table"]
        assert res["summary"][row]["median_s"] > 0
    assert json.loads((tmp_path / "bench.json").read_text())["summary"].keys() == set(BL.CONFIGS)
    # each configuration times its own row's PnP: localize_inloc's pooled RANSAC for the Baseline
    assert res["meta"]["localization"]["Baseline"]["hypotheses"] == "pooled"
    assert res["meta"]["localization"]["VA + PR"]["hypotheses"] == pipeline.VA_LOCALIZATION["hypotheses"]


@pytest.mark.slow
def test_ransac_noise_localizes_each_row_once_per_seed_and_reuses_the_results(ablation, tmp_path):
    kwargs = dict(seeds=(0, 1), rows=("Baseline", PV_ROW, BL.PR_ROW), json_path=tmp_path / "noise.json",
                  dataset=ablation["dataset"], checkpoints={"finetune": ablation["ckpt"]},
                  num_retrieved=3, resize_max=320)
    res = BN.main(ablation["out"], ablation["ds"], virtual_conf=ablation["virtual_conf"], **kwargs)
    assert "| Baseline | 2 |" in res["table"] and f"| {BL.PR_ROW} | 2 |" in res["table"]
    assert f"| {BL.PR_ROW} |" in res["differences"] and "| Baseline |" not in res["differences"]
    noise_dir = ablation["out"] / "ransac-noise"
    for seed in (0, 1):
        logs = json.loads((noise_dir / f"{pipeline.row_slug(BL.PR_ROW)}-seed{seed}.txt_logs.json").read_text())
        assert logs["conf"]["ransac_seed"] == seed and logs["refinement"] is not None
        assert set(res["evals"][BL.PR_ROW][seed]) >= {"all"}
        assert logs["conf"]["hypotheses"] == "per_view"
        base = json.loads((noise_dir / f"baseline-seed{seed}.txt_logs.json").read_text())
        assert base["conf"]["hypotheses"] == "pooled" and base["conf"]["ransac_seed"] == seed
        per_view = json.loads((noise_dir / f"{pipeline.row_slug(PV_ROW)}-seed{seed}.txt_logs.json").read_text())
        assert per_view["conf"]["hypotheses"] == "per_view" and per_view["retrieval"] == base["retrieval"]
    stamp = (noise_dir / "baseline-seed1.txt").stat().st_mtime_ns
    BN.main(ablation["out"], ablation["ds"], virtual_conf=ablation["virtual_conf"], **kwargs)
    assert (noise_dir / "baseline-seed1.txt").stat().st_mtime_ns == stamp  # reused, not localized again
    assert json.loads((tmp_path / "noise.json").read_text())["seeds"] == [0, 1]
    # a PR file written with another refinement conf (an earlier acceptance rule) is localized again
    pr_logs = noise_dir / f"{pipeline.row_slug(BL.PR_ROW)}-seed1.txt_logs.json"
    stale = json.loads(pr_logs.read_text())
    stale["refinement"]["accept"] = "always"
    pr_logs.write_text(json.dumps(stale))
    # and one written with the pooled PnP (before the VA rows' per-view hypotheses)
    pv_logs = noise_dir / f"{pipeline.row_slug(PV_ROW)}-seed1.txt_logs.json"
    stale = json.loads(pv_logs.read_text())
    stale["conf"].pop("hypotheses")
    pv_logs.write_text(json.dumps(stale))
    for p in (pr_logs, pv_logs):  # as a run of ours with the old rule wrote them: with their provenance sidecar
        provenance.write_record(p, provenance.read_state(p)[0])
    BN.main(ablation["out"], ablation["ds"], virtual_conf=ablation["virtual_conf"], **kwargs)
    assert json.loads(pr_logs.read_text())["refinement"]["accept"] == "shared_inliers"
    assert json.loads(pv_logs.read_text())["conf"]["hypotheses"] == "per_view"
    assert (noise_dir / "baseline-seed1.txt").stat().st_mtime_ns == stamp


@pytest.mark.slow
def test_ransac_noise_refuses_a_row_without_its_virtual_database(ablation):
    with pytest.raises(FileNotFoundError, match="no virtual database"):
        BN.main(ablation["out"], ablation["ds"], seeds=(0,), rows=("VA (RenderNet w/o local)",),
                dataset=ablation["dataset"], checkpoints={"finetune": ablation["ckpt"]})


@pytest.mark.slow
def test_ransac_noise_refuses_a_missing_checkpoint_before_localizing(ablation, tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoints not found"):
        BN.main(ablation["out"], ablation["ds"], seeds=(5,), rows=(BL.PR_ROW,), dataset=ablation["dataset"],
                checkpoints={"finetune": tmp_path / "best.pt"})
    assert not list((ablation["out"] / "ransac-noise").glob("*seed5*"))


def test_ransac_noise_check_reproduces_flags_a_different_pose(tmp_path):
    T = np.eye(4)
    write_poses(tmp_path / "a.txt", {"q1.jpg": T, "q2.jpg": T})
    write_poses(tmp_path / "b.txt", {"q1.jpg": T, "q2.jpg": T})
    moved = T.copy()
    moved[0, 3] = 0.1
    write_poses(tmp_path / "c.txt", {"q1.jpg": T, "q2.jpg": moved})
    assert BN.check_reproduces(tmp_path / "a.txt", tmp_path / "b.txt") is True
    assert BN.check_reproduces(tmp_path / "a.txt", tmp_path / "c.txt") is False
    assert BN.check_reproduces(tmp_path / "missing.txt", tmp_path / "a.txt") is None
    (tmp_path / "c.txt_logs.json").write_text(json.dumps({"backend": "hloc.localize_inloc"}))
    assert BN.check_reproduces(tmp_path / "c.txt", tmp_path / "a.txt") is None  # hloc's RANSAC: not comparable
