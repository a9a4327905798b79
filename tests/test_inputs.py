"""Inputs checked where they enter (issue 18, cases 8 to 10) and InLoc's metric in evaluate (issue 13, item 1).

Each observed case is reproduced with the input that was observed, then the new behaviour is asserted: a
clear error naming the file (and line), or a count that is printed and a warning (an error with strict).
"""

import argparse
import json
import logging
import subprocess
import sys

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hloc_rendernet import evaluate, figures, io, provenance
from hloc_rendernet.geometry import look_at_rotation, pose_matrix
from hloc_rendernet.rendernet import load_checkpoint
from hloc_rendernet.teachers.xfeat import load_xfeat_state_dict
from pipelines import inloc

R = look_at_rotation(10, 0)
GT = {f"query/iphone7/DUC{f}_IMG_000{i}.JPG": pose_matrix(R, [i, f, 0]) for f in (1, 2) for i in (1, 2)}


@pytest.fixture
def logs(caplog):
    """caplog of the package's logger (its propagate is off: caplog's handler is handed to it)."""
    log = logging.getLogger("hloc_rendernet")
    log.addHandler(caplog.handler)
    with caplog.at_level(logging.INFO, logger="hloc_rendernet"):
        yield caplog
    log.removeHandler(caplog.handler)


def _moved(T: np.ndarray, d: float, deg: float = 0.0) -> np.ndarray:
    """cam_from_world T with its centre moved by d (m) along the world's x and its frame turned by deg about y."""
    turn = pose_matrix(Rotation.from_euler("y", deg, degrees=True).as_matrix(), np.zeros(3))
    return turn @ T @ pose_matrix(np.eye(3), [-d, 0, 0])


def _results(offsets: dict[str, float]) -> dict[str, np.ndarray]:
    """Results of the GT queries named, each moved by its offset (m)."""
    return {n: _moved(GT[n], d) for n, d in offsets.items()}


# ---------------------------------------------------------------------------------------------
# Case 8: evaluation of incomplete or contradictory input


def test_ground_truth_lacking_results_queries_is_counted_warned_and_strict_refuses(tmp_path, logs, capsys):
    """Observed: a ground truth missing 2 of 4 queries gave rc 0, and the table said `queries 2` unexplained."""
    names = sorted(GT)
    io.write_poses(tmp_path / "results.txt", _results({n: 0.1 for n in names}))
    io.write_poses(tmp_path / "gt.txt", {n: GT[n] for n in names[:2]})  # DUC1's two only
    res = evaluate.main(tmp_path / "results.txt", tmp_path / "gt.txt", json_path=tmp_path / "eval.json")
    assert res["all"]["num_queries"] == 2 and res["all"]["recall"] == [100.0] * 3
    out = capsys.readouterr().out
    assert "4 in the results" in out and "2 not in the ground truth (not scored)" in out
    assert "0 without a result (failures)" in out
    assert "lacks 2 of the 4 queries" in logs.text and "DUC2_IMG_0001.JPG" in logs.text
    with pytest.raises(ValueError, match=r"gt.txt lacks 2 of the 4 queries of .*results.txt.*strict"):
        evaluate.main(tmp_path / "results.txt", tmp_path / "gt.txt", json_path=tmp_path / "strict.json", strict=True)
    assert not (tmp_path / "strict.json").exists()  # nothing written for a refused evaluation


def test_results_missing_queries_count_as_failures_and_are_printed(tmp_path, capsys):
    names = sorted(GT)
    io.write_poses(tmp_path / "results.txt", _results({n: 0.1 for n in names[:3]}))
    io.write_poses(tmp_path / "gt.txt", GT)
    res = evaluate.main(tmp_path / "results.txt", tmp_path / "gt.txt", strict=True)  # strict: only the reverse
    assert res["all"]["failures"] == 1 and res["all"]["recall"] == [75.0] * 3 and res["DUC2"]["failures"] == 1
    assert "1 without a result (failures)" in capsys.readouterr().out


def test_a_query_twice_in_a_results_file_is_an_error_naming_both_lines(tmp_path):
    """Observed: a results file with a query twice gave rc 0, the last line winning."""
    io.write_poses(tmp_path / "gt.txt", GT)
    name = sorted(GT)[0]
    lines = (tmp_path / "gt.txt").read_text().splitlines()
    (tmp_path / "results.txt").write_text("\n".join(lines + ["# a comment", lines[0].replace(" 0 ", " 3 ", 1)]) + "\n")
    with pytest.raises(io.FormatError, match=rf"results.txt:6: {name} already has a pose on line 1"):
        io.read_poses(tmp_path / "results.txt")
    with pytest.raises(io.FormatError, match=r"results.txt:6: .* line 1"):
        evaluate.main(tmp_path / "results.txt", tmp_path / "gt.txt")
    # the same query by its full name and by its file name (InLoc's results use the latter) contradicts too
    (tmp_path / "both.txt").write_text(lines[0] + "\n" + lines[0].split("/")[-1] + "\n")
    with pytest.raises(ValueError, match=r"both.txt: query/iphone7/DUC1_IMG_0001.JPG and DUC1_IMG_0001.JPG are "
                                         r"the same query twice"):
        evaluate.main(tmp_path / "both.txt", tmp_path / "gt.txt")


# ---------------------------------------------------------------------------------------------
# Case 9: camera lines


def test_a_camera_line_short_of_a_parameter_is_an_error_naming_file_and_line(tmp_path):
    """Observed: `SIMPLE_PINHOLE 4032 3024 3136 2016` (no cy) was accepted and gave a 628 m median error."""
    path = tmp_path / "queries_with_intrinsics.txt"
    path.write_text("query/iphone7/DUC1_IMG_0001.JPG SIMPLE_PINHOLE 4032 3024 3136 2016 1512\n"
                    "query/iphone7/DUC1_IMG_0002.JPG SIMPLE_PINHOLE 4032 3024 3136 2016\n")
    with pytest.raises(io.FormatError, match=r"queries_with_intrinsics.txt:2: camera model SIMPLE_PINHOLE takes "
                                             r"3 parameters \(f, cx, cy\), got 2"):
        io.read_intrinsics(path)
    # where the pipelines meet it: the dataset's query camera
    from hloc_rendernet.datasets.inloc import INTRINSICS_FILE, InLocDataset
    (tmp_path / INTRINSICS_FILE).write_text(path.read_text())
    with pytest.raises(io.FormatError, match=rf"{INTRINSICS_FILE}:2: camera model SIMPLE_PINHOLE takes 3"):
        InLocDataset(tmp_path).query_camera("query/iphone7/DUC1_IMG_0001.JPG")
    path.write_text("q.JPG PINHOLE 4032 3024 3136 3136 2016 1512 0.1\n")  # one too many
    with pytest.raises(io.FormatError, match=r"txt:1: camera model PINHOLE takes 4 parameters"):
        io.read_intrinsics(path)


def test_an_unknown_camera_model_is_an_error_naming_file_and_line(tmp_path):
    """Observed: an unknown model gave pybind11's RuntimeError, which names no file."""
    path = tmp_path / "queries_with_intrinsics.txt"
    path.write_text("# name MODEL w h params\n\nq.JPG SIMPLE_PINHOL 4032 3024 3136 2016 1512\n")
    with pytest.raises(io.FormatError, match=r"queries_with_intrinsics.txt:3: unknown camera model 'SIMPLE_PINHOL' "
                                             r"\(COLMAP's models: SIMPLE_PINHOLE, PINHOLE"):
        io.read_intrinsics(path)
    path.write_text("q.JPG INVALID 4032 3024 1 2 3\n")  # pycolmap's enum has it, COLMAP has no such camera
    with pytest.raises(io.FormatError, match="unknown camera model 'INVALID'"):
        io.read_intrinsics(path)


def test_every_colmap_model_is_read_with_pycolmaps_parameter_count(tmp_path):
    import pycolmap
    path = tmp_path / "q.txt"
    for model in ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"):
        n = len(pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1).params)
        path.write_text(f"q.JPG {model} 640 480 " + " ".join(["500"] + ["0.5"] * (n - 1)) + "\n")
        cam = io.read_intrinsics(path)["q.JPG"]
        assert cam["model"] == model and len(cam["params"]) == n
        pycolmap.Camera(model=model, width=640, height=480, params=cam["params"])  # what localize builds
    for bad, what in (("q.JPG PINHOLE 640 0 1 1 2 2", "size must be positive"),
                      ("q.JPG PINHOLE 640 480 1 nan 2 2", "must be finite"),
                      ("q.JPG SIMPLE_PINHOLE 640 480 -500 320 240", "focal length must be positive"),
                      ("q.JPG PINHOLE 640.5 480 1 1 2 2", "non-numeric"),
                      ("q.JPG PINHOLE 640 480 1 1 2 2\nq.JPG PINHOLE 640 480 1 1 2 2", "txt:2: q.JPG already has")):
        path.write_text(bad + "\n")
        with pytest.raises(io.FormatError, match=what):
            io.read_intrinsics(path)


# ---------------------------------------------------------------------------------------------
# Case 10: unreadable checkpoints


def _assert_no_unsafe_advice(err: BaseException):
    """Neither our message nor anything chained to it (printed in the traceback) suggests weights_only=False."""
    assert "weights_only" not in str(err) and "safe_globals" not in str(err)
    assert err.__cause__ is None and err.__suppress_context__


@pytest.mark.parametrize("content", ["random", "numpy", "empty", "truncated"])
def test_an_unreadable_checkpoint_names_the_file_and_never_suggests_weights_only_false(tmp_path, content):
    """Observed: random bytes were "not a readable RenderNet checkpoint", followed by torch's advice to rerun
    with weights_only=False."""
    path = tmp_path / "checkpoint.pt"
    if content == "random":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif content == "numpy":  # a pickle of objects other than tensors: torch suggests trusting it
        torch.save({"model": np.zeros(3)}, path)
    elif content == "empty":
        path.write_bytes(b"")
    else:
        torch.save({"model": {"w": torch.zeros(1000)}}, path)
        path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(ValueError, match=r"checkpoint.pt: not a readable RenderNet checkpoint \(\w+") as err:
        load_checkpoint(path)
    _assert_no_unsafe_advice(err.value)
    with pytest.raises(io.FormatError, match=r"checkpoint.pt: not a readable XFeat weights file") as err:
        load_xfeat_state_dict(path)
    _assert_no_unsafe_advice(err.value)


# ---------------------------------------------------------------------------------------------
# eval.json: its shape, its thresholds


def _res():
    return evaluate.evaluate(_results({n: 0.3 for n in GT}), GT)


@pytest.mark.parametrize("content, what", [
    ("[1, 2]", "holds a JSON object .* not a list"),
    ('{"Baseline": [50, 60, 70]}', "row 'Baseline' must be an object"),
    ('{"Baseline": {"DUC1": [50, 60, 70]}}', "row 'Baseline' must be an object"),
    ('{"Baseline": {"all": [50, 60]}}', r"row 'Baseline', 'all': expected 3 accuracies"),
    ('{"Baseline": {"all": [50, 60, "70"]}}', r"row 'Baseline', 'all': expected 3 accuracies"),
    ('{"Baseline": {"all": [50, 60, 70], "details": []}}', "'details' must be an object"),
    ('{"thresholds": "inloc", "Baseline": {"all": [50, 60, 70]}}', "'thresholds' entry must be"),
    ('{"thresholds": {"name": "inloc", "values": [[0.25, 10], [0.5]]}}', "'thresholds' entry must be"),
    ('{"Baseline": ', "is not valid JSON"),
])
def test_an_eval_json_of_the_wrong_shape_is_a_clear_error_and_left_untouched(tmp_path, content, what):
    path = tmp_path / "eval.json"
    path.write_text(content)
    with pytest.raises(provenance.ProvenanceError, match=r"eval.json exists but has no hloc_rendernet provenance"):
        evaluate.write_json(path, "VA", _res())  # not ours: never touched, whatever its shape
    provenance.write_record(path, evaluate.record(None))  # ours, but of the wrong shape (edited and re-recorded)
    with pytest.raises(io.FormatError, match=rf"eval.json.*{what}.*not overwriting it"):
        evaluate.write_json(path, "VA", _res())
    with pytest.raises(io.FormatError, match=rf"eval.json.*{what}"):
        evaluate.read_json(path)
    assert path.read_text() == content


def test_eval_json_keeps_its_shape_and_records_the_thresholds(tmp_path):
    path = evaluate.write_json(tmp_path / "eval.json", "Baseline", _res())
    evaluate.write_json(path, "VA (RenderNet)", _res())
    data = json.loads(path.read_text())
    assert list(data) == ["thresholds", "Baseline", "VA (RenderNet)"]
    assert data["thresholds"] == {"name": "inloc", "values": [[0.25, 10.0], [0.5, 10.0], [1.0, 10.0]]}
    for row in ("Baseline", "VA (RenderNet)"):
        assert set(data[row]) == {"DUC1", "DUC2", "all", "details"}
        assert data[row]["all"] == [0.0, 100.0, 100.0]  # 0.3 m: beyond 0.25 m, within 0.5 m
    record, rows = evaluate.read_json(path)
    assert record == data["thresholds"] and list(rows) == ["Baseline", "VA (RenderNet)"]
    with pytest.raises(ValueError, match="cannot be a row name"):
        evaluate.write_json(path, "thresholds", _res())


def test_rows_at_other_thresholds_are_never_merged(tmp_path):
    path = evaluate.write_json(tmp_path / "eval.json", "Baseline", _res())
    before = path.read_text()
    paper = evaluate.evaluate(_results({n: 0.3 for n in GT}), GT, "paper")
    with pytest.raises(ValueError, match=r"eval.json holds rows scored at InLoc's thresholds \(0.25 m, 10°\).*this "
                                         r"row at the paper's \(Aachen's\) thresholds.*--thresholds inloc"):
        evaluate.write_json(path, "VA", paper, thresholds="paper")
    assert path.read_text() == before
    # a file written before either record existed was scored at the paper's (the only set then): read as such,
    # but never written into (no provenance record: not provably ours)
    legacy = tmp_path / "legacy.json"
    legacy.write_text(json.dumps({"Baseline": evaluate.to_json_row(paper)}))
    assert evaluate.read_json(legacy)[0]["name"] == "paper"
    with pytest.raises(provenance.ProvenanceError, match="legacy.json exists but has no hloc_rendernet provenance"):
        evaluate.write_json(legacy, "VA", paper, thresholds="paper")


def test_inlocs_thresholds_by_default_and_the_papers_on_request(tmp_path, capsys):
    """(0.25 m, 10°) / (0.5 m, 10°) / (1 m, 10°) against (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°)."""
    assert evaluate.resolve_thresholds() == ("inloc", ((0.25, 10.0), (0.5, 10.0), (1.0, 10.0)))
    assert evaluate.resolve_thresholds("paper") == ("paper", ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0)))
    assert evaluate.resolve_thresholds([(0.25, 2), (0.5, 5), (5, 10)])[0] == "paper"
    assert evaluate.resolve_thresholds([(0.1, 1)]) == ("custom", ((0.1, 1.0),))
    with pytest.raises(ValueError, match="unknown thresholds 'aachen'"):
        evaluate.resolve_thresholds("aachen")
    # 0.1 m and 5° off: within all of InLoc's, only the loosest of the paper's; 3 m off: within the paper's 5 m only
    T = {n: _moved(GT[n], 0.1, 5.0) for n in GT}
    names = sorted(GT)
    T[names[3]] = _moved(GT[names[3]], 3.0)
    io.write_poses(tmp_path / "r.txt", T)
    io.write_poses(tmp_path / "gt.txt", GT)
    assert evaluate.main(tmp_path / "r.txt", tmp_path / "gt.txt")["all"]["recall"] == [75.0, 75.0, 75.0]
    table = capsys.readouterr().out
    assert "| Method (InLoc's thresholds) | DUC1 (0.25 m, 10° / 0.5 m, 10° / 1 m, 10°) |" in table
    assert evaluate.main(tmp_path / "r.txt", tmp_path / "gt.txt", thresholds="paper")["all"]["recall"] == \
        [0.0, 0.0, 100.0]
    assert "| Method (the paper's (Aachen's) thresholds) | DUC1 (0.25 m, 2° / 0.5 m, 5° / 5 m, 10°) |" in \
        capsys.readouterr().out


def test_the_clis_take_thresholds_and_strict(tmp_path):
    args = inloc.add_arguments(argparse.ArgumentParser()).parse_args(["--outputs", "o"])
    assert (args.thresholds, args.strict) == ("inloc", False)
    args = inloc.add_arguments(argparse.ArgumentParser()).parse_args(
        ["--outputs", "o", "--thresholds", "paper", "--strict"])
    assert (args.thresholds, args.strict) == ("paper", True)
    io.write_poses(tmp_path / "r.txt", GT)
    io.write_poses(tmp_path / "gt.txt", {n: GT[n] for n in sorted(GT)[:3]})
    cli = [sys.executable, "-m", "hloc_rendernet.evaluate", "--results", str(tmp_path / "r.txt"),
           "--gt", str(tmp_path / "gt.txt"), "--json", str(tmp_path / "eval.json"), "--thresholds", "paper"]
    run = subprocess.run(cli + ["--strict"], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "lacks 1 of the 4 queries" in run.stderr and not (tmp_path / "eval.json").exists()
    run = subprocess.run(cli, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "lacks 1 of the 4 queries" in run.stderr and "1 not in the ground truth (not scored)" in run.stdout
    assert json.loads((tmp_path / "eval.json").read_text())["thresholds"]["name"] == "paper"


def test_fig4_captions_judge_a_pose_at_the_thresholds():
    log = {"qvec": [1.0, 0, 0, 0], "tvec": [0.3, 0, 0]}
    T_gt = np.eye(4)
    inloc_thr, paper_thr = evaluate.THRESHOLD_SETS["inloc"], evaluate.THRESHOLD_SETS["paper"]
    assert figures._accuracy_caption(log, T_gt, inloc_thr) == "0.30 m, 0.0 deg: within (0.5 m, 10 deg)"
    assert figures._accuracy_caption({**log, "tvec": [7.0, 0, 0]}, T_gt, paper_thr) == \
        "7.00 m, 0.0 deg: beyond (5 m, 10 deg)"
