"""Issue 18 end to end on the tiny preset: two runs with other options into one outputs folder (obs. 1), another
checkpoint for a VA row (obs. 2). The second run refuses in one line naming the file and what differs;
``overwrite=True`` then gives the eval.json of a fresh run.

The dataset is the tiny preset's (seed 0) level cutouts only (48 of 144, symlinked): the chain is the same,
a run takes a few seconds on a shared 2-core machine.
"""

import json
import shutil

import pytest
import torch

from hloc_rendernet import provenance
from hloc_rendernet.provenance import ProvenanceError
from hloc_rendernet.rendernet import RenderNet, save_checkpoint
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from pipelines import inloc
from pipelines import rendernet as rn_pipeline
from test_build_virtual_db import TEACHERS

pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.slow]
KW = {"backend": "own", "num_retrieved": 5}
VA = "VA (RenderNet)"
FEW_VIEWS = {"directions": ["front"], "yaws": [0, 120, 240], "floors": {}}


@pytest.fixture(scope="module")
def level_ds(tiny_dataset_of, tmp_path_factory):
    """The tiny dataset of seed 0 with only its level (pitch 0) cutouts, symlinked."""
    src = tiny_dataset_of(0)
    root = tmp_path_factory.mktemp("level") / "dataset"
    root.mkdir()
    for entry in src.iterdir():
        if entry.name != "database":
            (root / entry.name).symlink_to(entry)
    (root / "database").mkdir()
    (root / "database" / "alignments").symlink_to(src / "database" / "alignments")
    for image in (src / "database" / "cutouts").rglob("*_0.jpg"):
        dst = root / image.relative_to(src)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.symlink_to(image)
        dst.with_name(image.name + ".mat").symlink_to(image.with_name(image.name + ".mat"))
    return root


def _eval(outputs):
    return json.loads((outputs / "eval.json").read_text())


def _refusal(e) -> str:
    msg = str(e.value)
    assert "\n" not in msg and "--overwrite" in msg and "another --outputs" in msg
    return msg


@pytest.fixture(scope="module")
def runs(level_ds, tmp_path_factory):
    """resize_max 160 then 200 into folder a, 200 then 160 into folder b (each refused, then overwritten)."""
    a, b = tmp_path_factory.mktemp("out-a"), tmp_path_factory.mktemp("out-b")
    out = {"a": a, "b": b}
    inloc.run(level_ds, a, resize_max=160, **KW)
    out["fresh160"] = _eval(a)
    with pytest.raises(ProvenanceError) as e:
        inloc.run(level_ds, a, resize_max=200, **KW)
    out["refusal_a"] = _refusal(e)
    inloc.run(level_ds, a, resize_max=200, overwrite=True, **KW)
    out["over200"] = _eval(a)
    inloc.run(level_ds, b, resize_max=200, **KW)  # the other order, starting from a fresh run of 200
    out["fresh200"] = _eval(b)
    with pytest.raises(ProvenanceError) as e:  # the issue saw an IndexError in localize.py here
        inloc.run(level_ds, b, resize_max=160, **KW)
    out["refusal_b"] = _refusal(e)
    inloc.run(level_ds, b, resize_max=160, overwrite=True, **KW)
    out["over160"] = _eval(b)
    return out


def test_changed_option_refused_then_overwritten_like_a_fresh_run(runs):
    a, b = runs["a"], runs["b"]
    # the features are named by their resize; the first file that depends on them and is not is refused
    model_a = a / "global-feats-xfeat-vlad-model.npz"
    assert str(model_a) in runs["refusal_a"] and "inputs.local_features was record:" in runs["refusal_a"]
    assert str(b / "global-feats-xfeat-vlad-model.npz") in runs["refusal_b"]
    assert "inputs.local_features" in runs["refusal_b"]
    assert runs["over200"] == runs["fresh200"] and runs["over160"] == runs["fresh160"]
    assert runs["fresh160"] != runs["fresh200"]  # the options matter: otherwise the test would show nothing
    # what the overwritten files record now is the second option's
    for folder, size in ((a, 200), (b, 160)):
        model = provenance.read_record(folder / "global-feats-xfeat-vlad-model.npz")
        feats = provenance.read_record(folder / f"feats-xfeat-n4096-r{size}.h5")
        assert feats["conf"]["preprocessing"]["resize_max"] == size
        assert model["inputs"]["local_features"] == "record:" + provenance.record_hash(feats)


def test_rerun_with_the_same_options_reuses_and_overwrite_recomputes_the_same(runs, level_ds):
    """A match is skipped as before (rows' numbers unchanged); overwrite=True in a new process recomputes our files
    (here: the registry of files made in this process is emptied, as in a new process) to the same numbers."""
    b = runs["b"]
    matches = b / "matches-xfeat-NN-mutual_pairs-query-vlad5.h5"
    before = matches.stat().st_mtime_ns
    inloc.run(level_ds, b, resize_max=160, **KW)
    assert matches.stat().st_mtime_ns == before and _eval(b) == runs["fresh160"]
    provenance._made.clear()
    inloc.run(level_ds, b, resize_max=160, overwrite=True, **KW)
    assert matches.stat().st_mtime_ns != before and _eval(b) == runs["fresh160"]


def _checkpoint(path, global_dim, seed):
    torch.manual_seed(seed)
    net = RenderNet({"descriptor_dim": 64, "global_dim": global_dim})
    return save_checkpoint(path, net, {"model": net.conf}, TEACHERS)


@pytest.fixture(scope="module")
def va_run(runs, level_ds, tmp_path_factory):
    """Obs. 2: a VA row with checkpoint A, then B into the same folder (refused), then B with overwrite."""
    tmp = tmp_path_factory.mktemp("va")
    out = tmp / "out"
    shutil.copytree(runs["b"], out)  # the baseline's files at resize_max 160, reused (a copy keeps their records)
    dim = GlobalModel.load(out / "global-feats-xfeat-vlad-model.npz").dim
    ck_a, ck_b = _checkpoint(tmp / "A.pt", dim, 0), _checkpoint(tmp / "B.pt", dim, 1)
    kw = {"rows": (VA,), "virtual_conf": FEW_VIEWS, "resize_max": 160, **KW}
    rn_pipeline.run(level_ds, out, checkpoints={"finetune": ck_a}, **kw)
    vdir = rn_pipeline.row_dir(out, VA)
    res = {"out": out, "vdir": vdir, "a": ck_a, "b": ck_b, "kw": kw,
           "record_a": provenance.read_record(vdir / "virtual-geometry.h5"), "row_a": _eval(out)[VA]}
    with pytest.raises(ProvenanceError) as e:
        rn_pipeline.run(level_ds, out, checkpoints={"finetune": ck_b}, **kw)
    res["refusal"] = _refusal(e)
    res["record_refused"] = provenance.read_record(vdir / "virtual-geometry.h5")
    res["row_refused"] = _eval(out)[VA]
    rn_pipeline.run(level_ds, out, checkpoints={"finetune": ck_b}, overwrite=True, **kw)
    return res


def test_other_checkpoint_refused_then_rebuilt(va_run):
    """Obs. 2: refused naming the virtual geometry and its checkpoint input; overwrite rebuilds the virtual views
    and records B."""
    vdir, geometry = va_run["vdir"], va_run["vdir"] / "virtual-geometry.h5"
    sha_a, sha_b = provenance.checkpoint_identity(va_run["a"]), provenance.checkpoint_identity(va_run["b"])
    assert va_run["record_a"]["inputs"]["checkpoint"] == sha_a
    msg = va_run["refusal"]
    assert str(geometry) in msg and f"inputs.checkpoint was {sha_a[:40]}" in msg and sha_b[:20] in msg
    assert va_run["record_refused"] == va_run["record_a"] and va_run["row_refused"] == va_run["row_a"]
    assert provenance.read_record(geometry)["inputs"]["checkpoint"] == sha_b
    assert provenance.read_record(vdir / "virtual-db-report.json")["inputs"]["checkpoint"] == sha_b
    for name in ("feats-xfeat-n4096-r160.h5", "global-feats-xfeat-vlad.h5"):  # the copies record build B only
        derived = provenance.read_record(vdir / name)["derived"]
        assert [d["inputs"]["checkpoint"] for d in derived] == [sha_b]
    assert set(_eval(va_run["out"])) >= {"Baseline", VA}  # the baseline's row is kept beside the rebuilt one
    assert provenance.read_record(va_run["out"] / "fig4.png")["step"] == "figures"


@pytest.mark.parametrize("name", ["results", "ablation.md", "fig4.png",
                                  "virtual/rendernet-finetune/virtual-db-report.json", "inloc-cutout-poses.json"])
def test_user_files_refused_and_left_byte_identical(va_run, level_ds, name, tmp_path):
    """Obs. 6: a user's file named like one of the pipeline's outputs is refused (one line naming it), even with
    overwrite, and left as it was."""
    out = va_run["out"]
    path = next(out.glob("*_va-rendernet.txt")) if name == "results" else out / name
    assert provenance.read_state(path)[1] == "ok" or name == "inloc-cutout-poses.json"  # ours before the swap
    aside = tmp_path / "aside"
    aside.mkdir()
    moved = [p for p in (path, provenance.sidecar(path)) if p.exists()]
    for p in moved:
        shutil.move(p, aside / p.name)
    mine = bytes(range(256)) + b"the user's own file\n"
    path.write_bytes(mine)
    try:
        with pytest.raises(ProvenanceError) as e:
            rn_pipeline.run(level_ds, out, checkpoints={"finetune": va_run["b"]}, overwrite=True, **va_run["kw"])
        msg = str(e.value)
        assert "\n" not in msg and str(path) in msg and "never overwritten" in msg
        assert path.read_bytes() == mine and not provenance.sidecar(path).exists()
    finally:
        path.unlink()
        for p in moved:
            shutil.move(aside / p.name, p)
