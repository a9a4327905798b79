"""The thread count's effect on a small end-to-end case: the baseline on the tiny preset, run as a user runs it
(``python -m pipelines.inloc``) under different ``OMP_NUM_THREADS``.

What docs/results.md ("The thread count moves the demo's table") states, checked here: one thread count gives the
same results file to the byte, run after run; another thread count changes the local features only by rounding
(a few equal-score keypoints swap at the cut, descriptors move by about one float16 step), and everything
downstream (the seeded RANSACs, hence the poses) may differ from there on."""

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import TINY_SETTINGS

REPO = Path(__file__).resolve().parents[1]
MIN_SAME_KEYPOINTS = 0.98  # per image: the share of keypoints found at the same position under both thread counts
MAX_DESCRIPTOR_CHANGE = 1e-3  # at those keypoints: about four float16 steps of a unit descriptor's entries
MAX_SCORE_CHANGE = 1e-3


def _baselines(dataset: Path, runs: dict[Path, int]) -> list[Path]:
    """The baseline pipeline in fresh processes, side by side, one per outputs folder with its number of OpenMP
    threads; the outputs folders. (Side by side only shares the cores: each run's results depend on its own
    thread count alone.)"""
    procs = []
    for outputs, threads in runs.items():
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        cmd = [sys.executable, "-m", "pipelines.inloc", "--dataset", str(dataset), "--outputs", str(outputs),
               "--backend", "own", "--num_retrieved", "3", "--resize_max", str(TINY_SETTINGS["resize_max"])]
        log = outputs.with_name(outputs.name + ".log")  # a file, not a pipe: a full pipe would stall a run
        with open(log, "w") as fd:
            procs.append((subprocess.Popen(cmd, cwd=REPO, env=env, stdout=fd, stderr=subprocess.STDOUT), log))
    for proc, log in procs:
        assert proc.wait(timeout=600) == 0, log.read_text()[-3000:]
    return list(runs)


def _groups(path: Path) -> dict:
    """{image name: {keypoints (N, 2), descriptors (N, D) float32, scores (N,)}} of a features.h5."""
    out = {}
    with h5py.File(path, "r") as fd:
        def visit(name, obj):
            if isinstance(obj, h5py.Group) and "keypoints" in obj:
                out[name] = {"keypoints": obj["keypoints"][()], "descriptors": obj["descriptors"][()].T.astype(
                    np.float32), "scores": obj["scores"][()].astype(np.float32)}
        fd.visititems(visit)
    return out


@pytest.mark.slow
def test_one_thread_count_repeats_and_another_moves_features_by_rounding_only(tiny, tmp_path):
    one, again, two = _baselines(tiny, {tmp_path / "one-thread": 1, tmp_path / "one-thread-again": 1,
                                        tmp_path / "two-threads": 2})

    results = sorted(p.name for p in one.glob("InLoc_*_baseline.txt"))
    assert len(results) == 1
    assert (one / results[0]).read_bytes() == (again / results[0]).read_bytes()  # the same thread count: the same
    features = next(one.glob("feats-*.h5")).name
    a, b, c = (_groups(d / features) for d in (one, again, two))
    assert set(a) == set(b) == set(c) and a
    for name in a:
        for key in ("keypoints", "descriptors", "scores"):
            np.testing.assert_array_equal(a[name][key], b[name][key], err_msg=f"{name} {key}, one thread twice")
        dist, idx = cKDTree(c[name]["keypoints"]).query(a[name]["keypoints"])
        same = dist < 1e-3
        assert same.mean() >= MIN_SAME_KEYPOINTS, f"{name}: {same.mean():.3f} of the keypoints kept their position"
        assert np.abs(a[name]["descriptors"][same] - c[name]["descriptors"][idx[same]]).max() <= MAX_DESCRIPTOR_CHANGE
        assert np.abs(a[name]["scores"][same] - c[name]["scores"][idx[same]]).max() <= MAX_SCORE_CHANGE
    assert (two / results[0]).is_file()  # localized under both; its poses may differ (see the module docstring)
