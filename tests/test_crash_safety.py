"""Crash safety of HDF5 writes (issue 18, item 3): SIGKILL at seeded random moments, rerun, compare.

Always on: 5 kills (``HLOC_RENDERNET_KILL_TESTS=N``: N) of a subprocess writing groups through :class:`io.atomic_h5` with a checkpoint after every
group (no torch import: a fraction of a second per run). ``HLOC_RENDERNET_KILL_TESTS=N`` also kills the real steps
(extract_features and match_features on the tiny preset) N times each (the issue's 20; slow on a shared CPU).
"""

import os
import random
import signal
import subprocess
import sys
import time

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


def _run(args, env=None, kill_after=None):
    proc = subprocess.Popen([sys.executable, *args], env={**os.environ, **(env or {})},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if kill_after is None:
        assert proc.wait(timeout=600) == 0
        return
    time.sleep(kill_after)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def _kill_and_resume(tmp_path, args_of, reference, kills: int, seed: int, duration: float, env=None):
    rng = random.Random(seed)
    path = tmp_path / "killed.h5"
    for _ in range(kills):
        _run(args_of(path), env, kill_after=rng.uniform(0, duration))
        if path.exists():  # after any kill: absent, or an openable file with complete groups
            with h5py.File(path, "r") as fd:
                assert "__partial__" not in fd
                fd.visititems(lambda n, o: o[()] if isinstance(o, h5py.Dataset) else None)
    _run(args_of(path), env)
    assert h5_content(path) == h5_content(reference)


def test_kill_atomic_writer(tmp_path):
    ref = tmp_path / "ref.h5"
    t0 = time.perf_counter()
    _run(["-c", WRITER, str(ref)])
    duration = time.perf_counter() - t0
    _kill_and_resume(tmp_path, lambda p: ["-c", WRITER, str(p)], ref, kills=KILLS or 5, seed=0, duration=duration)


@pytest.mark.skipif(not KILLS, reason="set HLOC_RENDERNET_KILL_TESTS=20 to kill the real steps")
def test_kill_steps(tiny_dataset_of, tmp_path):
    root = tiny_dataset_of(0)
    env = {"HLOC_RENDERNET_H5_CHECKPOINT_S": "0", "OMP_NUM_THREADS": "1"}
    names = sorted(p.relative_to(root).as_posix() for p in (root / "database").rglob("*.jpg"))[:6]
    lst = tmp_path / "list.txt"
    lst.write_text("\n".join(names) + "\n")
    code = ("import sys; from hloc_rendernet import extract_features as E; c = E.with_resize_max(E.confs['xfeat'], "
            "160); E.main(c, sys.argv[1], feature_path=sys.argv[2], image_list=sys.argv[3])")
    ref = tmp_path / "ref-feats.h5"
    t0 = time.perf_counter()
    _run(["-c", code, str(root), str(ref), str(lst)], env)
    duration = time.perf_counter() - t0
    _kill_and_resume(tmp_path, lambda p: ["-c", code, str(root), str(p), str(lst)], ref, KILLS, 1, duration, env)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a in names[:3] for b in names[3:]))
    mcode = ("import sys; from hloc_rendernet import match_features as M; "
             "M.main(M.confs['NN-mutual'], sys.argv[1], sys.argv[2], matches=sys.argv[3])")
    mref = tmp_path / "ref-matches.h5"
    t0 = time.perf_counter()
    _run(["-c", mcode, str(pairs), str(ref), str(mref)], env)
    duration = time.perf_counter() - t0
    mpath = tmp_path / "killed-matches.h5"
    rng = random.Random(2)
    for _ in range(KILLS):
        _run(["-c", mcode, str(pairs), str(ref), str(mpath)], env, kill_after=rng.uniform(0, duration))
    _run(["-c", mcode, str(pairs), str(ref), str(mpath)], env)
    assert h5_content(mpath) == h5_content(mref)
