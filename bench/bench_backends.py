"""Per-query cost of our steps against hloc's own, on the same features and the same pairs, interleaved.

On an outputs folder of :mod:`pipelines.inloc` (or ``pipelines.synthetic``), the Baseline's features file and
retrieval pairs (named by its results' logs) are reused; for each query of a seeded subset, its pairs are matched
and the query localized by each variant in turn (:func:`hloc_rendernet.backends.get_steps`): ``own``, this
package's match_features + localize; ``hloc``, hloc's match_features + localize_inloc with our confs registered;
``hloc-matcher``, the same with hloc's own matcher model of that conf name (``hloc:NN-mutual``, where hloc has
one: what a stock hloc script runs on these features). The order rotates from query to query; the files go into a
scratch folder. Extraction and retrieval are not timed: every variant reads the same files. Database-side work
(our per-database keypoint 3D, built once) is done before the first query, which is a warm-up for all. The poses
and the matches of the others are compared with ours as a check.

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
from hloc_rendernet.io import parse_pairs, parse_retrieval, read_matches, read_poses, write_pairs

BACKENDS = ("own", "hloc")
LABELS = {"own": "own", "hloc": "hloc, our matcher model registered", "hloc-matcher": "hloc, hloc's own matcher model"}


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
    variants = {"own": ("own", files["matcher"]), "hloc": ("hloc", files["matcher"])}
    steps = {b: backends.get_steps(b) for b in BACKENDS}
    from hloc import match_features as h_match  # after get_steps("hloc"): hloc is importable and registered
    if files["matcher"] in h_match.confs:
        variants["hloc-matcher"] = ("hloc", backends.HLOC_NAME_PREFIX + files["matcher"])
    else:
        logger.info("hloc has no matcher conf %r of its own: no hloc-matcher row.", files["matcher"])
    work = Path(scratch or tempfile.mkdtemp(prefix="bench-backends-"))
    work.mkdir(parents=True, exist_ok=True)
    times = {v: [] for v in variants}
    poses = {v: {} for v in variants}
    names = list(variants)
    same_matches = {v: [] for v in names[1:]}  # per pair: (the same matches as ours, ours not theirs, ours)
    for i, q in enumerate(chosen):
        pairs = work / f"pairs-{i}.txt"
        write_pairs(pairs, [(q, r) for r in retrieval[q]])
        order = names[i % len(names):] + names[:i % len(names)]  # each variant first in turn
        matches = {}
        for v in order:
            backend, conf = variants[v]
            out = work / v / str(i)
            out.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            matches[v] = steps[backend].match(conf, pairs, files["features"], matches=out / "matches.h5")
            t1 = time.perf_counter()
            results = steps[backend].localize_baseline(dataset_dir, pairs, files["features"], matches[v],
                                                       out / "results.txt", dataset=dataset)
            t2 = time.perf_counter()
            if i > 0:  # the first query warms every variant up (and builds our database-side files)
                times[v].append((t1 - t0, t2 - t1))
            poses[v].update(read_poses(results))
        for v in names[1:]:
            for a, b in parse_pairs(pairs):
                ours, theirs = (set(map(tuple, read_matches(matches[x], a, b)[0].tolist())) for x in ("own", v))
                same_matches[v].append((ours == theirs, len(ours - theirs), len(ours)))
    out = {"queries": len(chosen) - 1, "retrieved": len(next(iter(retrieval.values()))), "threads": threads,
           "variants": {v: {"backend": b, "matcher": c} for v, (b, c) in variants.items()}}
    own_total = np.array(times["own"]).sum(1)
    for v in names:
        t = np.array(times[v])
        out[v] = {"match_s": float(np.median(t[:, 0])), "localize_s": float(np.median(t[:, 1])),
                  "total_s": float(np.median(t.sum(1))), "ratio_over_own": float(np.median(t.sum(1) / own_total))}
        if v != "own":
            agree = [pose_error(poses["own"][n], poses[v][n]) for n in poses["own"] if n in poses[v]]
            out[v].update(same_pose=int(sum(dt < 0.01 and dr < 0.1 for dt, dr in agree)), compared=len(agree),
                          same_matches=int(sum(m[0] for m in same_matches[v])), pairs=len(same_matches[v]),
                          ours_not_theirs=int(sum(m[1] for m in same_matches[v])),
                          our_matches=int(sum(m[2] for m in same_matches[v])))
    # the keys of the two-backend version
    out.update(ratio_hloc_over_own=out["hloc"]["ratio_over_own"], same_pose=out["hloc"]["same_pose"],
               compared=out["hloc"]["compared"])
    if scratch is None:
        shutil.rmtree(work, ignore_errors=True)
    return out


def table(res: dict) -> str:
    lines = [f"Per query ({res['queries']} queries, top-{res['retrieved']}, {res['threads']} thread(s); medians; "
             "x ours: the median of the per-query ratios):", "",
             "| steps | matcher conf | matching | 2D-3D + PnP | total | x ours | same matches as ours | same pose |",
             "|---|---|---|---|---|---|---|---|"]
    for v, spec in res["variants"].items():
        r = res[v]
        same = ("", "") if v == "own" else (
            f"{r['same_matches']} / {r['pairs']} pairs ({r['ours_not_theirs']} of our {r['our_matches']} matches not "
            "theirs)", f"{r['same_pose']} / {r['compared']}")
        lines.append(f"| {LABELS[v]} | `{spec['matcher']}` | {r['match_s']:.2f} s | {r['localize_s']:.2f} s | "
                     f"{r['total_s']:.2f} s | {r['ratio_over_own']:.2f} | {same[0]} | {same[1]} |")
    lines += ["", "Same pose: < 1 cm, < 0.1° (every query, the warm-up included). hloc's own nearest_neighbor does "
              "not renormalise the float16-stored descriptors as ours does, so a few near-tied matches differ."]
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
    for v in list(res["variants"])[1:]:
        logger.info("%s / ours: %.2f x per query.", LABELS[v], res[v]["ratio_over_own"])
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
