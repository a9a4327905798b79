"""Per-query cost of our steps against hloc's own, on the same features and the same pairs, interleaved.

On an outputs folder of :mod:`pipelines.inloc` (or ``pipelines.synthetic``), the Baseline's features file and
retrieval pairs (named by its results' logs) are reused; for each query of a seeded subset, its pairs are matched
and the query localized by each backend in turn (:func:`hloc_rendernet.backends.get_steps`: ``own``, this
package's match_features + localize; ``hloc``, hloc's match_features + localize_inloc with our confs registered),
the order rotating from query to query, into a scratch folder. Extraction and retrieval are not timed: both
backends read the same files. Database-side work (our per-database keypoint 3D, built once) is done before the
first query, which is a warm-up for both backends. The poses of the two backends are compared as a check.

    python -m bench.bench_backends --outputs OUT --dataset DATA [--num_queries 8] [--threads 1] [--json FILE]

Needs hloc. On a busy 2-core machine use ``--threads 1`` and compare the ratio, not the seconds.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hloc_rendernet import backends, filenames, logger
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.geometry import pose_error
from hloc_rendernet.io import parse_retrieval, read_poses, write_pairs

BACKENDS = ("own", "hloc")


def baseline_files(outputs: Path) -> dict:
    """features, matches conf name and retrieval pairs of the Baseline run in ``outputs`` (from its logs)."""
    pattern = filenames.logs(filenames.results("", "*", "*", "*", "", "baseline")).name  # the Baseline's logs
    logs = sorted(Path(outputs).glob(pattern))
    if not logs:
        raise FileNotFoundError(f"no Baseline results logs ({pattern}) in {outputs}: run python -m pipelines.inloc "
                                f"--outputs {outputs} first")
    data = json.loads(logs[0].read_text())
    matcher = logs[0].name.split("_")[3]  # InLoc_hloc-rendernet_{local}_{matcher}_{global}{k}_baseline.txt
    return {"features": Path(data["features"]), "retrieval": Path(data["retrieval"]), "matcher": matcher}


def run(outputs: Path, dataset_dir: Path, num_queries: int = 8, seed: int = 0, threads: int | None = 1,
        scratch: Path | None = None) -> dict:
    if threads:
        torch.set_num_threads(threads)
    files = baseline_files(outputs)
    retrieval = parse_retrieval(files["retrieval"])
    rng = np.random.default_rng(seed)
    queries = sorted(retrieval)
    chosen = [queries[i] for i in sorted(rng.choice(len(queries), min(num_queries + 1, len(queries)),
                                                    replace=False))]
    dataset = InLocDataset(dataset_dir, cache_dir=outputs)
    steps = {b: backends.get_steps(b) for b in BACKENDS}
    work = Path(scratch or tempfile.mkdtemp(prefix="bench-backends-"))
    work.mkdir(parents=True, exist_ok=True)
    times = {b: [] for b in BACKENDS}
    poses = {b: {} for b in BACKENDS}
    for i, q in enumerate(chosen):
        pairs = work / f"pairs-{i}.txt"
        write_pairs(pairs, [(q, r) for r in retrieval[q]])
        order = BACKENDS if i % 2 == 0 else BACKENDS[::-1]
        for b in order:
            out = work / b / str(i)
            out.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            matches = steps[b].match(files["matcher"], pairs, files["features"], matches=out / "matches.h5")
            t1 = time.perf_counter()
            results = steps[b].localize_baseline(dataset_dir, pairs, files["features"], matches, out / "results.txt",
                                                 dataset=dataset)
            t2 = time.perf_counter()
            if i > 0:  # the first query warms both up (and builds our database-side files)
                times[b].append((t1 - t0, t2 - t1))
            poses[b].update(read_poses(results))
    agree = []
    for name in poses["own"]:
        if name in poses["hloc"]:
            dt, dr = pose_error(poses["own"][name], poses["hloc"][name])
            agree.append(dt < 0.01 and dr < 0.1)
    out = {"queries": len(chosen) - 1, "retrieved": len(next(iter(retrieval.values()))), "threads": threads,
           "same_pose": int(sum(agree)), "compared": len(agree)}
    for b in BACKENDS:
        t = np.array(times[b])
        out[b] = {"match_s": float(np.median(t[:, 0])), "localize_s": float(np.median(t[:, 1])),
                  "total_s": float(np.median(t.sum(1)))}
    out["ratio_hloc_over_own"] = float(np.median(np.array(times["hloc"]).sum(1) / np.array(times["own"]).sum(1)))
    if scratch is None:
        shutil.rmtree(work, ignore_errors=True)
    return out


def table(res: dict) -> str:
    lines = [f"Per query ({res['queries']} queries, top-{res['retrieved']}, {res['threads']} thread(s); medians):",
             "", "| steps | matching | 2D-3D + PnP | total | x ours |", "|---|---|---|---|---|"]
    for b in BACKENDS:
        r = res[b]
        ratio = 1.0 if b == "own" else res["ratio_hloc_over_own"]
        lines.append(f"| {b} | {r['match_s']:.2f} s | {r['localize_s']:.2f} s | {r['total_s']:.2f} s | {ratio:.2f} |")
    lines += ["", f"Same pose (< 1 cm, < 0.1°) on {res['same_pose']} of {res['compared']} queries."]
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--outputs", type=Path, required=True, help="outputs folder of the Baseline run")
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--num_queries", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--scratch", type=Path, help="keep the per-query files here (default: a temporary folder)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    res = run(args.outputs, args.dataset, args.num_queries, args.seed, args.threads, args.scratch)
    print(table(res))
    logger.info("hloc's steps / ours: %.2f x per query.", res["ratio_hloc_over_own"])
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
