"""VA's augmented retrieval, and the overlaps of views that have no cutout (bench_va's ground truth)."""

import numpy as np
import pytest

from hloc_rendernet import pairs_from_retrieval, provenance
from hloc_rendernet.datasets import synthetic
from hloc_rendernet.datasets.inloc import parse_cutout_name
from hloc_rendernet.io import parse_pairs

REAL = [("q1", "db/a"), ("q1", "db/b"), ("q2", "db/c")]
JOINT = [("q1", "virtual/x"), ("q1", "db/a"), ("q1", "virtual/y"), ("q2", "db/d"), ("q2", "virtual/z"),
         ("q3", "virtual/w")]


def test_augmented_pairs_keep_the_real_top_k_and_add_the_virtual_views():
    assert pairs_from_retrieval.augmented_pairs(REAL, JOINT) == [
        ("q1", "db/a"), ("q1", "db/b"), ("q1", "virtual/x"), ("q1", "virtual/y"),
        ("q2", "db/c"), ("q2", "virtual/z"), ("q3", "virtual/w")]


def _write(path, pairs):
    rec = provenance.make_record("pairs_from_retrieval", {"num_matched": len(pairs)}, {})
    provenance.write_text(path, pairs_from_retrieval.pairs_text(pairs), rec)
    return path


def test_augment_file_records_reuses_and_refuses(tmp_path):
    real, joint = _write(tmp_path / "real.txt", REAL), _write(tmp_path / "joint.txt", JOINT)
    out = pairs_from_retrieval.augment(real, joint, tmp_path / "aug.txt")
    assert parse_pairs(out) == pairs_from_retrieval.augmented_pairs(REAL, JOINT)
    before = out.stat().st_mtime_ns
    assert pairs_from_retrieval.augment(real, joint, out).stat().st_mtime_ns == before  # same inputs: reused
    _write(joint, JOINT[:2])
    with pytest.raises(provenance.ProvenanceError):  # another joint ranking: refused without overwrite
        pairs_from_retrieval.augment(real, joint, out)
    augmented = parse_pairs(pairs_from_retrieval.augment(real, joint, out, overwrite=True))
    assert augmented == REAL[:2] + [("q1", "virtual/x"), REAL[2]]
    hand = tmp_path / "hand.txt"
    hand.write_text("q1 db/a\n")
    with pytest.raises(provenance.ProvenanceError):  # a file without our record is never replaced
        pairs_from_retrieval.augment(real, joint, hand, overwrite=True)
    assert hand.read_text() == "q1 db/a\n"
    with pytest.raises(ValueError, match="real-only pairs hold virtual views"):
        pairs_from_retrieval.augment(joint, joint, tmp_path / "bad.txt")


def test_view_overlap_agrees_with_the_generators_on_cutouts(tiny):
    knobs, seed = synthetic.dataset_knobs(tiny)
    truth = {}
    for line in (tiny / "query_overlaps.txt").read_text().splitlines():
        q, r, v = line.split()
        truth[(q, r)] = float(v)
    diffs = []
    for floor in synthetic.FLOORS:
        scene = synthetic.build_floor(knobs, seed, floor)
        scans = dict(scene.scans)
        for i in range(len(scene.query_poses())):
            q = f"{synthetic.QUERY_DIR}/{floor}_IMG_{i + 1:04d}.JPG"
            points, n_total = synthetic.query_points(scene, i)
            other = synthetic.cutout_name(floor, scene.scans[0][0], 0, 30)
            for r in sorted({r for (qq, r) in truth if qq == q}) + [other]:
                c = parse_cutout_name(r)
                pose = synthetic.cutout_pose(scans[c.scan], c.yaw, c.pitch)
                ours = synthetic.view_overlap(scene, points, n_total, synthetic.cutout_camera(knobs), pose,
                                              knobs["overlap_depth_tol"])
                diffs.append(abs(ours - truth.get((q, r), 0.0)))
    diffs = np.array(diffs)
    assert len(diffs) >= 8 and np.median(diffs) < 0.01 and diffs.max() < 0.1


def test_dataset_knobs_needs_a_generated_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a complete generated dataset"):
        synthetic.dataset_knobs(tmp_path)
