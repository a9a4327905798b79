"""The Python sections of bench/device_check.sh, and the assembly of its one JSON file.

    python -m bench.device_check environment --json FILE [--threads T]
    python -m bench.device_check cuda_tests --json FILE --junit FILE [--tests tests]
    python -m bench.device_check build --dataset DIR --workdir DIR --checkpoint CKPT --views N --json FILE
    python -m bench.device_check assemble --sections DIR --logs DIR --output FILE --dry_run 0|1 --budget S --start T

``cuda_tests`` runs with pytest the tests whose skip marks name CUDA (a ``skipif`` decorator, a parametrize
mark or a module's ``pytestmark`` mentioning ``cuda``), found by reading tests/test_*.py, and counts the outcomes
from pytest's JUnit XML. ``build`` runs ``python -m hloc_rendernet.build_virtual_db`` in a child process on the
files of ``--workdir`` (copies of the database's, see device_check.sh) with ``--max_views``: wall time, peak RSS,
the report's seconds per view, and the extrapolation to InLoc's 5,556 views against the paper-scale target
(10 minutes on one GPU); stopped 20 s before the section's limit, it reports the views written by then
(``partial``, seconds per view = wall / views: an upper bound). ``assemble`` folds the sections' ``NAME.meta`` and
``NAME.json`` into the output.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import platform
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
INLOC_VIEWS = 5556
TARGET_MINUTES = 10.0
SECTIONS = ("environment", "cuda_tests", "train", "prepare", "build", "localization", "rendernet")
FEATURES = "feats-xfeat-n4096-r640.h5"
GLOBAL = "global-feats-xfeat-vlad.h5"


def _run(cmd: list[str]) -> str | None:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=20, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


# ---------------------------------------------------------------------------------------------
# environment


def environment(threads: int | None = None) -> dict:
    import torch
    env = {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count(),
           "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "torch_threads": threads or torch.get_num_threads(),
           "torch": torch.__version__, "torch_cuda": torch.version.cuda,
           "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
           "cuda_available": torch.cuda.is_available(), "device_count": torch.cuda.device_count(),
           "commit": _run(["git", "-C", str(ROOT), "rev-parse", "HEAD"]),
           "dirty": bool(_run(["git", "-C", str(ROOT), "status", "--porcelain"]))}
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        env.update(device=p.name, capability=f"{p.major}.{p.minor}", memory_gb=p.total_memory / 2**30,
                   multiprocessors=p.multi_processor_count, bf16=torch.cuda.is_bf16_supported())
        query = "name,driver_version,memory.total,power.limit,clocks.max.sm,mig.mode.current"
        smi = _run(["nvidia-smi", f"--query-gpu={query}",
                    "--format=csv,noheader"])
        env["nvidia_smi"] = smi
    else:
        env["device"] = "cpu"
    for pkg in ("kornia", "pycolmap", "h5py", "numpy", "opencv-python", "opencv-python-headless", "hloc"):
        try:  # the installed distributions' versions, without importing them
            env[f"{pkg}_version"] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            env[f"{pkg}_version"] = None
    return env


# ---------------------------------------------------------------------------------------------
# cuda_tests


def _mentions_cuda(node) -> bool:
    return "cuda" in ast.unparse(node).lower()


def cuda_tests(tests_dir: Path) -> list[str]:
    """pytest node ids of the tests that a mark skips without CUDA: ``file::test`` (or ``file`` where the
    module's ``pytestmark`` names CUDA)."""
    ids = []
    for path in sorted(Path(tests_dir).glob("test_*.py")):
        tree = ast.parse(path.read_text(), str(path))
        rel = path.relative_to(ROOT) if path.is_absolute() and ROOT in path.parents else path
        module_mark = any(isinstance(n, ast.Assign) and any(getattr(t, "id", None) == "pytestmark" for t in n.targets)
                          and _mentions_cuda(n.value) for n in tree.body)
        if module_mark:
            ids.append(str(rel))
            continue
        for n in ast.walk(tree):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.name.startswith("test") \
                    and any(_mentions_cuda(d) for d in n.decorator_list):
                ids.append(f"{rel}::{n.name}")
    return ids


def run_cuda_tests(tests_dir: Path, junit: Path) -> dict:
    ids = cuda_tests(tests_dir)
    out = {"tests": ids, "passed": 0, "failed": 0, "errors": 0, "skipped": 0, "collected": 0}
    if not ids:
        return out
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={junit}",
                           *ids], cwd=ROOT, capture_output=True, text=True)
    out["seconds"], out["pytest_rc"] = time.perf_counter() - t, proc.returncode
    print(proc.stdout[-5000:], proc.stderr[-3000:], sep="\n")
    if not Path(junit).exists():
        raise RuntimeError(f"pytest wrote no {junit} (exit {proc.returncode})")
    cases = ET.parse(junit).getroot().iter("testcase")
    results = {}
    for c in cases:
        kind = next((k for k in ("failure", "error", "skipped") if c.find(k) is not None), "passed")
        results[f"{c.get('classname')}::{c.get('name')}"] = kind
    out["collected"] = len(results)
    for kind in results.values():
        out[{"failure": "failed", "error": "errors"}.get(kind, kind)] += 1
    out["outcomes"] = results
    return out


# ---------------------------------------------------------------------------------------------
# build


def build(dataset: Path, workdir: Path, checkpoint: Path, views: int, inloc_views: int = INLOC_VIEWS) -> dict:
    """``views`` virtual views built by the build_virtual_db CLI in a child process (see the module docstring)."""
    workdir = Path(workdir)
    out = workdir / "out"
    out.mkdir(parents=True, exist_ok=True)
    if (workdir / "inloc-cutout-poses.json").exists():  # recovered once by device_prepare
        (out / "inloc-cutout-poses.json").write_bytes((workdir / "inloc-cutout-poses.json").read_bytes())
    cmd = [sys.executable, "-m", "hloc_rendernet.build_virtual_db", "--dataset", str(dataset),
           "--features", str(workdir / FEATURES), "--global_features", str(workdir / GLOBAL),
           "--checkpoint", str(checkpoint), "--outputs", str(out),
           "--virtual_conf", str(workdir / "virtual_views.yaml"),
           "--no_validate", "--max_views", str(views)]
    print("+", " ".join(cmd), flush=True)
    # stop the build before the section's limit (device_check.sh exports it) and report the views it wrote
    limit = float(os.environ.get("DEVICE_CHECK_LIMIT") or 0) - 20
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT)
    partial = False
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if limit > 0 and time.perf_counter() - t > limit:
            proc.terminate()
            _, status, usage = os.wait4(proc.pid, 0)
            partial = True
            break
        time.sleep(0.2)
    wall = time.perf_counter() - t
    rc = os.waitstatus_to_exitcode(status)
    import h5py  # (not hloc_rendernet.io: this process stays light, without torch)

    def list_h5_names(path):  # the virtual views' groups (nested under virtual/...)
        names = []
        with h5py.File(path, "r") as fd:
            fd.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Group) and "points3d" in o else None)
        return names

    geometry = out / "virtual-geometry.h5"
    if partial:
        print(f"build: stopped after {wall:.0f} s (the section's limit); counting the views written", flush=True)
        names = list_h5_names(geometry) if geometry.exists() else []
        report = {"total": None, "written": len(names), "seconds_per_view": wall / len(names) if names else None}
    else:
        if rc != 0:
            raise RuntimeError(f"build_virtual_db exited with {rc}")
        report = json.loads((out / "virtual-db-report.json").read_text())
    written, spv = int(report["written"]), report.get("seconds_per_view")
    if not written or spv is None:
        raise RuntimeError(f"build_virtual_db wrote no view ({out / 'virtual-db-report.json'}: {report})")
    with h5py.File(geometry, "r") as fd:
        camera = fd[list_h5_names(geometry)[0]]["camera"]
        size = [int(camera.attrs["width"]), int(camera.attrs["height"])]
    wall_per_view = wall / written
    res = {"views_requested": views, "sampled": report["total"], "written": written, "partial": partial,
           "skipped_few_keypoints": len(report.get("skipped_few_keypoints") or []), "validated": False,
           "image_size": size, "seconds_per_view": spv, "build_loop_seconds": spv * written, "wall_s": wall,
           "wall_per_view": wall_per_view, "peak_rss_mb": usage.ru_maxrss / 1024, "inloc_views": inloc_views,
           "inloc_minutes": spv * inloc_views / 60, "inloc_minutes_wall": wall_per_view * inloc_views / 60,
           "target_minutes": TARGET_MINUTES}
    res["meets_target"] = res["inloc_minutes"] <= TARGET_MINUTES
    print(f"build: {written} views at {size[0]} x {size[1]}, {spv:.4f} s / view ({wall:.1f} s wall): "
          f"{res['inloc_minutes']:.1f} min for {inloc_views:,} views (target {TARGET_MINUTES:.0f} min)")
    return res


# ---------------------------------------------------------------------------------------------
# assemble


def _tail(path: Path, n: int = 3000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def summary(sections: dict) -> dict:
    """The headline numbers of the sections that gave a result (None where a section did not)."""
    def res(name):  # a failed cuda_tests section has a result too (its counts)
        s = sections.get(name, {})
        return s.get("result") if s.get("status") == "ok" or name == "cuda_tests" else None

    out = {}
    env = sections.get("environment", {}).get("result") or {}
    out["device"], out["torch"], out["cuda"] = env.get("device"), env.get("torch"), env.get("torch_cuda")
    if (t := res("cuda_tests")) is not None:
        out["cuda_tests"] = {k: t[k] for k in ("passed", "failed", "errors", "skipped")}
    if (t := res("train")) is not None:
        out["train"] = {k: t[k] for k in ("steps_per_s", "images_per_s", "batch_size", "image_size", "amp")}
    if (t := res("build")) is not None:
        out["build"] = {k: t[k] for k in ("written", "image_size", "seconds_per_view", "inloc_minutes",
                                          "target_minutes", "meets_target")}
    if (t := res("localization")) is not None:
        out["localization_median_s"] = {k: v["median_s"] for k, v in t["summary"].items()}
    if (t := res("rendernet")) is not None:
        out["rendernet_total_median_s"] = {f"{r['size']} {r['device']} {r['threads']}": r["median_s"]["total"]
                                           for r in t["speed"]}
    out["sections_ok"] = sum(s.get("status") == "ok" for s in sections.values())
    out["sections"] = len(sections)
    return out


def assemble(sec_dir: Path, logs: Path, output: Path, dry_run: bool, budget: float, start: float,
             preset: str | None = None) -> dict:
    sections = {}
    for name in SECTIONS:
        meta = Path(sec_dir) / f"{name}.meta"
        if not meta.exists():
            sections[name] = {"status": "not run", "rc": None, "seconds": None, "limit_s": None, "cpu_seconds": None,
                              "result": None}
            continue
        status, rc, seconds, limit, cpu, *reason = meta.read_text().split()
        entry = {"status": status, "rc": int(rc), "seconds": float(seconds), "limit_s": float(limit),
                 "cpu_seconds": float(cpu), "result": None}
        if reason:
            entry["reason"] = " ".join(reason)
        path = Path(sec_dir) / f"{name}.json"
        if path.exists():
            try:
                entry["result"] = json.loads(path.read_text())
            except ValueError as e:
                entry["result_error"] = f"{path}: {e}"
        if status == "ok" and entry["result"] is None:
            entry["status"], entry["reason"] = "failed", f"exited 0 without writing {path.name}"
        if entry["status"] != "ok":
            entry["log_tail"] = _tail(Path(logs) / f"{name}.log")
        if name == "localization" and entry["result"]:
            entry["result"].pop("per_query", None)  # kept in the log folder's copy, not in the summary file
        sections[name] = entry
    doc = {"dry_run": bool(dry_run), "preset": preset, "budget_s": float(budget),
           "started": datetime.fromtimestamp(start, timezone.utc).isoformat(),
           "total_seconds": time.time() - start, "logs": str(logs),
           "environment": (sections["environment"].get("result") or {}), "sections": sections}
    doc["summary"] = summary(sections)
    output = Path(output)
    tmp = output.with_name(output.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=str))
    tmp.replace(output)
    for name in SECTIONS:  # the full section outputs beside the logs
        path = Path(sec_dir) / f"{name}.json"
        if path.exists():
            (Path(logs) / f"{name}.json").write_bytes(path.read_bytes())
    s = doc["summary"]
    print(f"device_check: {s['sections_ok']} / {s['sections']} sections ok in {doc['total_seconds']:.0f} s -> {output}")
    print(json.dumps(s, indent=1, default=str))
    return doc


def _write(path: Path, data: dict):
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=1, default=str))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("environment")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--threads", type=int)
    p = sub.add_parser("cuda_tests")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--junit", type=Path, required=True)
    p.add_argument("--tests", type=Path, default=ROOT / "tests")
    p = sub.add_parser("build")
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--workdir", type=Path, required=True, help="the database files' copies and virtual_views.yaml")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--views", type=int, default=500)
    p.add_argument("--inloc_views", type=int, default=INLOC_VIEWS)
    p.add_argument("--json", type=Path, required=True)
    p = sub.add_parser("assemble")
    p.add_argument("--sections", type=Path, required=True)
    p.add_argument("--logs", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--dry_run", type=int, default=0)
    p.add_argument("--budget", type=float, required=True)
    p.add_argument("--start", type=float, required=True)
    p.add_argument("--preset")
    args = parser.parse_args()
    if args.command == "environment":
        _write(args.json, environment(args.threads))
    elif args.command == "cuda_tests":
        res = run_cuda_tests(args.tests, args.junit)
        _write(args.json, res)
        sys.exit(1 if res["failed"] or res["errors"] else 0)  # the section fails; its counts are kept
    elif args.command == "build":
        _write(args.json, build(args.dataset, args.workdir, args.checkpoint, args.views, args.inloc_views))
    else:
        assemble(args.sections, args.logs, args.output, bool(args.dry_run), args.budget, args.start, args.preset)
