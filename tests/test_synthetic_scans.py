"""What real scans have (registration error, depth noise, missing returns, exposure) and resumable generation."""

import filecmp
import json

import numpy as np
import pytest
import scipy.io

from hloc_rendernet.datasets import synthetic
from hloc_rendernet.datasets.synthetic import cameras, generate, writers
from hloc_rendernet.datasets.inloc import InLocDataset, read_alignment

from conftest import TINY_SEED

SCANS_ON = {"base": "tiny", "registration_error": (0.03, 0.3), "depth_noise": (0.005, 0.002),
            "scan_max_range": 4.0, "missing_dark": (60.0, 0.8), "missing_random": 0.01,
            "scan_exposure": (0.6, 1.6), "scan_white_balance": 0.05}


def _same_tree(a, b) -> list[str]:
    """Relative paths of the files that differ (or exist on one side only) between two dataset folders."""
    cmp, diff = filecmp.dircmp(a, b), []

    def walk(c, prefix=""):
        diff.extend(prefix + n for n in c.left_only + c.right_only + c.diff_files + c.funny_files)
        _, mismatch, errors = filecmp.cmpfiles(c.left, c.right, c.same_files, shallow=False)
        diff.extend(prefix + n for n in mismatch + errors)
        for name, sub in c.subdirs.items():
            walk(sub, f"{prefix}{name}/")
    walk(cmp)
    return diff


def test_scan_knobs_off_keep_the_earlier_markers(tiny):
    marker = json.loads((tiny / synthetic.MARKER).read_text())
    assert not set(synthetic.SCAN_KNOBS_OFF) & set(marker["config"])
    inloc = generate._marker("inloc", 0, synthetic.resolve_preset("inloc")[1])
    assert set(synthetic.SCAN_KNOBS_OFF) <= set(inloc["config"])


def test_inloc_preset_has_inloc_proportions():
    knobs = synthetic.resolve_preset("inloc")[1]
    scans = sum(synthetic.per_floor(knobs["scans_per_floor"], f) for f in synthetic.FLOORS)
    cutouts = scans * len(synthetic.CUTOUT_YAWS) * len(synthetic.CUTOUT_PITCHES)
    assert cutouts >= 2500 and knobs["queries_per_floor"] >= 50
    assert 40 / cutouts < 0.02  # top-40 retrieval takes under 2% of the database (InLoc: 0.85%)


@pytest.fixture(scope="module")
def scanned(tmp_path_factory):
    return synthetic.main(tmp_path_factory.mktemp("scans") / "dataset", preset=SCANS_ON, seed=TINY_SEED)


def test_registration_error_moves_the_alignment_only(scanned, tiny):
    exact = tiny
    for floor in synthetic.FLOORS:
        for path in sorted((exact / "database/alignments" / floor / "transformations").glob("*.txt")):
            P_true = read_alignment(path)
            P = read_alignment(scanned / path.relative_to(exact))
            dt = np.linalg.norm(P[:3, 3] - P_true[:3, 3])
            angle = np.degrees(np.arccos(np.clip((np.trace(P[:3, :3].T @ P_true[:3, :3]) - 1) / 2, -1, 1)))
            assert 0 < dt < 0.03 * 5 and 0 < angle < 0.3 * 5
    # the queries' ground truth is the exact one
    assert (scanned / "query_poses.txt").read_text() == (exact / "query_poses.txt").read_text()


def test_missing_returns_noise_and_exposure(scanned, tiny):
    exact = tiny
    names = InLocDataset(exact).database_names()
    nan_exact = nan_scanned = 0
    gains = {}
    for name in names[::7]:
        a = scipy.io.loadmat(exact / f"{name}.mat")
        b = scipy.io.loadmat(scanned / f"{name}.mat")
        xa, xb = a["XYZcut"], b["XYZcut"]
        nan_exact += np.isnan(xa).any(-1).sum()
        nan_scanned += np.isnan(xb).any(-1).sum()
        both = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
        if both.sum() < 50:  # a view of windows or of surfaces beyond the range
            continue
        err = np.linalg.norm(xa[both] - xb[both], axis=-1)
        assert 0 < np.median(err) < 0.05 and (np.linalg.norm(xb[both], axis=-1) <= 4.0 + 0.1).all()
        scan = name.split("/")[-2]
        gains.setdefault(scan, []).append(b["RGBcut"].mean() / max(a["RGBcut"].mean(), 1e-6))
    assert nan_scanned > nan_exact
    per_scan = [np.median(g) for g in gains.values()]
    assert max(per_scan) / min(per_scan) > 1.05  # the scans were exposed differently
    # every cutout is still posed from its XYZcut (DLT + refinement on the noisy, holey points)
    ds = InLocDataset(scanned, cache_dir=scanned.parent / "cache")
    cam, T, _ = ds.cutout_pose(names[0])
    assert cam["width"] == synthetic.PRESETS["tiny"]["cutout_size"][0]


@pytest.mark.slow
def test_killed_generation_resumes_to_the_same_bytes(tmp_path, tiny, monkeypatch):
    fresh = tiny
    out = tmp_path / "dataset"
    calls = {"n": 0}
    overlaps = cameras._overlaps

    def dying(*args, **kwargs):  # the run dies after a few cutouts, as a kill would stop it
        calls["n"] += 1
        if calls["n"] > 25:
            raise KeyboardInterrupt("killed")
        return overlaps(*args, **kwargs)

    monkeypatch.setattr(writers, "_overlaps", dying)
    with pytest.raises(KeyboardInterrupt):
        synthetic.main(out, preset="tiny", seed=TINY_SEED, workers=1)
    assert (out / synthetic.PARTIAL_MARKER).exists() and (out / synthetic.RESUME_DIR).exists()
    monkeypatch.setattr(writers, "_overlaps", overlaps)
    measured = {"n": 0}
    measurement = writers.scan_measurement

    def counting(*args, **kwargs):  # called once per cutout rendered
        measured["n"] += 1
        return measurement(*args, **kwargs)

    monkeypatch.setattr(writers, "scan_measurement", counting)
    synthetic.main(out, preset="tiny", seed=TINY_SEED, workers=1)
    assert not (out / synthetic.RESUME_DIR).exists()
    assert _same_tree(fresh, out) == []
    # the 25 cutouts finished before the kill were not rendered again
    assert measured["n"] == len(InLocDataset(fresh).database_names()) - 25
