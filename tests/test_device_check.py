"""bench/device_check.sh --dry-run: every section runs on the CPU (same scripts, small numbers) into one JSON.

On the session's tiny dataset (conftest's ``tiny``, generated once): about a minute of CPU.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bench import device_check as DC

ROOT = Path(__file__).resolve().parents[1]


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@pytest.mark.slow
def test_dry_run_writes_every_section_with_numbers(tmp_path, tiny):
    out = tmp_path / "x.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHON": sys.executable}
    env.pop("OUT", None)
    proc = subprocess.run(["bash", str(ROOT / "bench" / "device_check.sh"), "--dry-run", "--output", str(out),
                           "--dataset", str(tiny), "--workdir", str(tmp_path / "work")],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    sections = doc["sections"]
    assert doc["dry_run"] is True and set(sections) == set(DC.SECTIONS)
    failed = {k: (s["status"], s.get("log_tail", "")[-1500:]) for k, s in sections.items() if s["status"] != "ok"}
    assert not failed, failed
    for name, s in sections.items():
        assert _number(s["seconds"]) and _number(s["cpu_seconds"]) and s["seconds"] <= s["limit_s"] + 15, name
    assert doc["environment"]["torch"] and doc["environment"]["cpus"] >= 1
    assert doc["environment"]["omp_num_threads"] == "1"
    tests = sections["cuda_tests"]["result"]
    assert "tests/test_render.py::test_cuda_matches_cpu" in tests["tests"]
    assert all(_number(tests[k]) for k in ("passed", "failed", "skipped")) and tests["failed"] == 0
    assert tests["passed"] + tests["skipped"] == len(tests["tests"])
    train = sections["train"]["result"]
    assert train["steps"] == 2 and train["batch_size"] == 2 and train["losses_finite"]
    assert _number(train["steps_per_s"]) and train["steps_per_s"] > 0 and _number(train["images_per_s"])
    build = sections["build"]["result"]
    assert build["written"] >= 1 and _number(build["seconds_per_view"]) and _number(build["inloc_minutes"])
    assert math.isclose(build["inloc_minutes"], build["seconds_per_view"] * 5556 / 60)
    loc = sections["localization"]["result"]["summary"]
    assert set(loc) == {"Baseline", "VA", "VA + PR"} and all(_number(v["median_s"]) for v in loc.values())
    rows = sections["rendernet"]["result"]["speed"]
    assert rows and all(_number(r["median_s"]["total"]) for r in rows)
    assert _number(sections["prepare"]["result"]["virtual_views"])
    summary = doc["summary"]
    assert summary["sections_ok"] == len(DC.SECTIONS)
    assert {"cuda_tests", "train", "build", "localization_median_s", "rendernet_total_median_s"} <= set(summary)
    assert (out.parent / "x_logs" / "train.log").exists()


def test_a_failing_section_is_recorded_and_the_json_still_written(tmp_path):
    """A section that fails (here: prepare on a folder that is no dataset) is recorded with its log, the sections
    that need it are skipped with the reason, those not selected (--sections) too, and the JSON is written."""
    out = tmp_path / "y.json"
    (tmp_path / "empty").mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHON": sys.executable}
    proc = subprocess.run(["bash", str(ROOT / "bench" / "device_check.sh"), "--dry-run", "--output", str(out),
                           "--dataset", str(tmp_path / "empty"), "--workdir", str(tmp_path / "work"),
                           "--sections", "prepare", "build"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sections = json.loads(out.read_text())["sections"]
    assert sections["prepare"]["status"] == "failed" and "InLoc" in sections["prepare"]["log_tail"]
    for name in ("build", "localization", "rendernet"):
        assert sections[name]["status"] == "skipped" and "prepare" in sections[name]["reason"]
    for name in ("environment", "cuda_tests", "train"):
        assert sections[name]["status"] == "skipped" and "not selected" in sections[name]["reason"]
