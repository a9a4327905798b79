"""bench_pnp: a finished row's PnP under conf variants, interleaved, on the tiny preset's baseline."""

import json

import pytest

from bench import bench_pnp
from hloc_rendernet import provenance

from conftest import copy_outputs

pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.slow]


def test_variants_of_a_row_are_timed_compared_and_scored(tiny, tiny_baseline_of, tmp_path):
    out = copy_outputs(tiny_baseline_of("own")[0], tmp_path / "out")
    variants = [{}, {"hypotheses": "per_view", "per_view_min_inlier_ratio": None},
                {"hypotheses": "per_view", "per_view_min_inlier_ratio": 0.2}]
    report = tmp_path / "pnp.json"
    res = bench_pnp.main(out, "Baseline", variants, dataset_dir=tiny, json_path=report)
    queries = res["queries"]
    assert len(queries) == 4 and all(len(v["seconds"]) == len(queries) for v in res["variants"])
    data = json.loads(report.read_text())
    lines = data["table"].splitlines()
    assert len(lines) == 2 + len(variants)
    assert f"| {len(queries)} / {len(queries)} |" in lines[2]  # the first variant is its own reference
    assert provenance.read_record(report)["step"] == "bench_pnp"
    with pytest.raises(ValueError, match="unknown localize conf keys.*'per_view_ratio'"):
        bench_pnp.main(out, "Baseline", [{"per_view_ratio": 0.2}], dataset_dir=tiny)
    with pytest.raises(FileNotFoundError, match="no results logs of row 'VA \\(RenderNet\\)'"):
        bench_pnp.main(out, "VA (RenderNet)", variants, dataset_dir=tiny)
