"""Crash safety of HDF5 writes (issue 18, item 3): SIGKILL at seeded random moments, rerun, compare.

Always on: 5 kills of a subprocess writing groups through :class:`io.atomic_h5` with a checkpoint after every
group (no torch import: a fraction of a second per run). ``HLOC_RENDERNET_KILL_TESTS=N`` kills the real steps
instead, N times each: extract_features and match_features on the tiny preset, build_virtual_db on the level
cutouts of its DUC1 (the shared ``env`` fixture); after every kill each file is absent or opens with complete
groups, and the rerun after the last kill gives the uninterrupted run's content (every dataset and attribute).
The issue's test is N=20 (60 kills; docs/design.md, "Output folders"); it takes minutes, mostly interpreter and
torch start-up of the killed processes.
"""

import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

KILLS = int(os.environ.get("HLOC_RENDERNET_KILL_TESTS", "0"))
WRITER = r'''
import sys, numpy as np
from hloc_rendernet import provenance
from hloc_rendernet.io import atomic_h5, list_h5_names, write_group
path = sys.argv[1]
rec = provenance.make_record("extract_features", {"n": 40}, {})
done = set(list_h5_names(path)) if provenance.prepare(path, rec) == "reuse" else set()
with atomic_h5(path, rec, interval_s=0) as out:
    for i in range(40):
        name = f"db/img{i:03d}.png"
        if name not in done:
            rng = np.random.default_rng(i)
            write_group(out.fd, name, {"keypoints": rng.random((500, 2), np.float32),
                                       "descriptors": rng.random((64, 500)).astype(np.float16)})
            out.tick()
'''


def h5_content(path) -> dict:
    """Every dataset's value and every attribute of a file, by path."""
    out = {}
    with h5py.File(path, "r") as fd:
        out["/attrs"] = dict(fd.attrs)

        def visit(name, obj):
            out[name + "/attrs"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()].tolist()
        fd.visititems(visit)
    return out


def _run(args, env=None, kill_after=None) -> bool:
    """Run python with args; with kill_after, SIGKILL it after that many seconds. Returns whether it was killed
    before it finished."""
    with tempfile.TemporaryFile() as err:  # a file, not a pipe: a full pipe would stall the process before the kill
        proc = subprocess.Popen([sys.executable, *args], env={**os.environ, **(env or {})},
                                stdout=subprocess.DEVNULL, stderr=err)
        if kill_after is None:
            proc.wait(timeout=600)
            err.seek(0)
            assert proc.returncode == 0, err.read().decode()[-2000:]
            return False
        try:
            proc.wait(timeout=kill_after)
            return False  # finished first
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return True


def _check_openable(path):
    """After a kill: absent, or an HDF5 file that opens, with no partial group, whose datasets all read."""
    if path.exists():
        with h5py.File(path, "r") as fd:
            assert "__partial__" not in fd, path
            fd.visititems(lambda n, o: o[()] if isinstance(o, h5py.Dataset) else None)


def _kill_and_resume(args, paths, references, kills: int, seed: int, window: tuple[float, float], env=None,
                     reset=None) -> dict:
    """Kill ``args`` ``kills`` times at seeded random moments in ``window`` (seconds after the start), each time
    resuming what the kills before left; after every kill each file must be absent or complete. A run that ends
    before its kill (a resumed run has less to do) must have made the references' content; its files are then
    deleted (``reset``) and the kills go on from scratch. After the last kill a rerun must make the references'
    content. Returns the counts."""
    rng = random.Random(seed)
    stats = {"kills": 0, "kills_leaving_files": 0, "finished_before_the_kill": 0, "resumes_compared": 0}
    reset = reset or (lambda: [p.unlink() for p in paths if p.exists()])

    def compare():
        for p, ref in zip(paths, references):
            assert h5_content(p) == h5_content(ref), p
        stats["resumes_compared"] += 1
    while stats["kills"] < kills:
        assert stats["finished_before_the_kill"] <= 2 * kills, stats
        killed = _run(args, env, kill_after=rng.uniform(*window))
        for p in paths:
            _check_openable(p)
        if killed:
            stats["kills"] += 1
            stats["kills_leaving_files"] += any(p.exists() for p in paths)
        else:
            stats["finished_before_the_kill"] += 1
            compare()
            reset()
    _run(args, env)
    compare()
    return stats


def _timed(args, env=None, watch=None) -> tuple[float, float]:
    """(seconds a run takes, seconds until ``watch`` (the atomic_h5 partial file it writes) first appears)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, *args], env={**os.environ, **(env or {})},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = None
    while proc.poll() is None:
        if first is None and watch is not None and Path(watch).exists():
            first = time.perf_counter() - t0
        time.sleep(0.005)
    assert proc.returncode == 0, args
    duration = time.perf_counter() - t0
    return duration, first if first is not None else 0.0


def _window(timing) -> tuple[float, float]:
    """Kill moments: from half the start-up (the imports) to the end of the uninterrupted run, so that most
    kills land while files are written."""
    duration, first = timing
    return first / 2, duration


@pytest.mark.slow
def test_kill_atomic_writer(tmp_path):
    ref, path = tmp_path / "ref.h5", tmp_path / "killed.h5"
    timing = _timed(["-c", WRITER, str(ref)], watch=tmp_path / "ref.h5.partial")
    _kill_and_resume(["-c", WRITER, str(path)], [path], [ref], kills=5, seed=0, window=_window(timing))


ENV = {"HLOC_RENDERNET_H5_CHECKPOINT_S": "0", "OMP_NUM_THREADS": "1"}
needs_kills = pytest.mark.skipif(not KILLS, reason="set HLOC_RENDERNET_KILL_TESTS=20 to kill the real steps")
EXTRACT = ("import sys; from hloc_rendernet import extract_features as E; c = E.with_resize_max(E.confs['xfeat'], "
           "160); E.main(c, sys.argv[1], feature_path=sys.argv[2], image_list=sys.argv[3])")
MATCH = ("import sys; from hloc_rendernet import match_features as M; "
         "M.main(M.confs['NN-mutual'], sys.argv[1], sys.argv[2], matches=sys.argv[3])")
BUILD = r'''
import shutil, sys, torch
from pathlib import Path
from hloc_rendernet import build_virtual_db as B
from hloc_rendernet.datasets import synthetic as S
from hloc_rendernet.datasets.inloc import InLocDataset, parse_cutout_name
class TruePoses(InLocDataset):  # the generator's exact cutout poses (as tests/test_build_virtual_db.py)
    def cutout_pose(self, name):
        p = parse_cutout_name(name)
        return S.cutout_camera("tiny"), S.cutout_pose(self.scan_alignment(name), p.yaw, p.pitch), 0.0
root, clean, ckpt, poses, out = sys.argv[1:]
out = Path(out)
if not out.exists():  # the real files, copied once (the views go into the copies)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)  # a copy a kill interrupted
    shutil.copytree(clean, tmp)
    tmp.rename(out)
B.main(None, out / "feats.h5", out / "global-feats.h5", ckpt, out / "vdb", poses=poses, dataset=TruePoses(root),
       conf={"validate": False})
'''


@pytest.fixture(scope="module")
def step_inputs(tiny_dataset_of, tmp_path_factory):
    """24 database images of the tiny preset and their features (the uninterrupted run)."""
    root = tiny_dataset_of(0)
    tmp = tmp_path_factory.mktemp("kill")
    names = sorted(p.relative_to(root).as_posix() for p in (root / "database").rglob("*.jpg"))[:24]
    lst = tmp / "list.txt"
    lst.write_text("\n".join(names) + "\n")
    ref = tmp / "ref-feats.h5"
    timing = _timed(["-c", EXTRACT, str(root), str(ref), str(lst)], ENV, watch=tmp / "ref-feats.h5.partial")
    return {"root": root, "names": names, "list": lst, "ref": ref, "timing": timing}


def _report(step, stats, t0):
    print(f"\nkill test {step}: {stats}, {time.perf_counter() - t0:.0f} s")


@needs_kills
def test_kill_extract_features(step_inputs, tmp_path):
    t0 = time.perf_counter()
    s = step_inputs
    path = tmp_path / "killed-feats.h5"
    stats = _kill_and_resume(["-c", EXTRACT, str(s["root"]), str(path), str(s["list"])], [path], [s["ref"]],
                             KILLS, 1, _window(s["timing"]), ENV)
    _report("extract_features", stats, t0)


@needs_kills
def test_kill_match_features(step_inputs, tmp_path):
    t0 = time.perf_counter()
    s, names = step_inputs, step_inputs["names"]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a in names[:6] for b in names[6:]))
    mref, mpath = tmp_path / "ref-matches.h5", tmp_path / "killed-matches.h5"
    timing = _timed(["-c", MATCH, str(pairs), str(s["ref"]), str(mref)], ENV, watch=tmp_path / "ref-matches.h5.partial")
    stats = _kill_and_resume(["-c", MATCH, str(pairs), str(s["ref"]), str(mpath)], [mpath], [mref], KILLS, 2,
                             _window(timing), ENV)
    _report("match_features", stats, t0)


@needs_kills
def test_kill_build_virtual_db(env, tmp_path):
    """build_virtual_db writes three HDF5 files (the views into copies of features.h5 / global-feats.h5, and the
    geometry); a view counts as built when it is in all three, so a kill between their checkpoints rebuilds it."""
    import shutil

    from hloc_rendernet import virtual_views as V
    t0 = time.perf_counter()
    views = [v for v in V.sample_poses(env["dataset"], ["DUC1"]) if v["direction"] == "front"][:8]
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps([{"name": v["name"], "camera": v["camera"],
                                  "cam_from_world": np.asarray(v["cam_from_world"]).tolist(),
                                  "floor": v.get("floor"), "scan": v.get("scan")} for v in views]))

    def args(out):
        return ["-c", BUILD, str(env["ds"]), str(env["clean"]), str(env["ckpt"]), str(poses), str(out)]
    ref, out = tmp_path / "ref", tmp_path / "killed"
    timing = _timed(args(ref), ENV, watch=ref / "vdb" / "virtual-geometry.h5.partial")
    files = ("feats.h5", "global-feats.h5", "vdb/virtual-geometry.h5")
    stats = _kill_and_resume(args(out), [out / f for f in files], [ref / f for f in files], KILLS, 3, _window(timing),
                             ENV, reset=lambda: shutil.rmtree(out))
    _report("build_virtual_db", stats, t0)
