"""Per-query cost of the Baseline rows with different local features and matchers, interleaved in one process.

    python -m bench.bench_teacher_cost --outputs OUT_XFEAT OUT_ALIKED [--dataset DATA] [--num_queries 6]
        [--threads 1] [--json FILE]

Each OUT is a baseline folder of :mod:`pipelines.inloc` / :mod:`pipelines.rendernet` on the same dataset, with its
own local features and matcher (e.g. ``--local aliked-n16 --matcher aliked+lightglue``). Each query of a seeded
subset (the first, one more, a warm-up) goes through every folder's ``Baseline`` (localize_inloc's pooled
RANSAC) and ``Baseline (per-view hypotheses)`` (the VA rows' PnP) in turn, the order rotating from query to query:
the query's features extracted from its image, its retrieval, the matching of its pairs and the 2D-3D + PnP, as
:mod:`bench.bench_localization` times them (its classes). Prints median seconds per query, each step's share and
the ratio to the first folder's Baseline.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch

from bench.bench_localization import STEPS, Bench, Config, QueryFeatures, ablation_files, read_logs, summarize
from hloc_rendernet import extract_features, localize, match_features, provenance
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.hloc_va import VA_LOCALIZATION

ROWS = {"Baseline": {}, "Baseline (per-view hypotheses)": VA_LOCALIZATION}


def main(outputs: list[Path], dataset_dir: Path, num_queries: int = 6, seed: int = 0, threads: int | None = None,
         json_path: Path | None = None, dataset=None) -> dict:
    """{"summary": {config: summarize's entry}, "table": markdown, "meta"}; configs named ``<local> + <matcher>:
    <row>``, the first the reference of the ratios."""
    report = provenance.report_record(json_path, "bench_teacher_cost")
    if threads:
        torch.set_num_threads(threads)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dataset = dataset if dataset is not None else InLocDataset(dataset_dir, cache_dir=Path(outputs[0]))
    db_names = dataset.database_names()
    benches, names, logs = [], [], {}
    for out in outputs:
        files = ablation_files(Path(out))
        local_conf = extract_features.with_resize_max(extract_features.confs[files["local"]], files["resize_max"])
        points3d = localize.db_points.main(files["baseline"]["features"], dataset.world_xyz, db_names,
                                           dataset_root=dataset.root)
        configs = []
        for row, over in ROWS.items():
            name = f"{files['local']} + {files['matcher']}: {row}"
            configs.append(Config(name, files["baseline"], db_names, dataset, match_features.confs[files["matcher"]],
                                  device, {**localize.confs["inloc"], **over}, points3d=points3d))
            names.append(name)
            if not over:  # the folder's own Baseline logs: the bench's poses must be its
                logs[name] = ((read_logs(files["baseline"]["logs"]) or {}).get("loc") or {})
        benches.append(Bench(dataset, QueryFeatures(local_conf, dataset_dir, device), configs,
                             files["num_retrieved"], device.type == "cuda"))
    runs = [(b, c) for b in benches for c in b.configs]
    queries = sorted(set(runs[0][1].pairs) & set(dataset.query_names()))
    if not queries:
        raise ValueError(f"no query of {outputs[0]}'s pairs is in {dataset_dir}")
    chosen = np.random.default_rng(seed).choice(queries, min(num_queries + 1, len(queries)), replace=False).tolist()
    warmup, subset = chosen[0], chosen[1:] or chosen
    load_start = tuple(round(x, 2) for x in os.getloadavg())
    per_query = {c.name: [] for _, c in runs}
    for bench, cfg in runs:
        with bench.instrumented():
            bench.run(cfg, warmup)
    for i, q in enumerate(subset):
        for j in range(len(runs)):
            bench, cfg = runs[(i + j) % len(runs)]
            with bench.instrumented():
                per_query[cfg.name].append(bench.run(cfg, q))
    load_end = tuple(round(x, 2) for x in os.getloadavg())
    for _, cfg in runs:
        cfg.close()
    agree = [logs[n][r["query"]]["success"] == r["success"] and logs[n][r["query"]]["num_inliers"] == r["num_inliers"]
             for n in logs for r in per_query[n] if r["query"] in logs[n]]
    checks = f"{sum(agree)}/{len(agree)}"
    summary = summarize({"Baseline": per_query[names[0]], **per_query})
    summary.pop("Baseline")
    lines = ["| configuration | s / query (median) | x first | " + " | ".join(STEPS) + " | localized | keypoints |",
             "|---" * (5 + len(STEPS)) + "|"]
    for name in names:
        s = summary[name]
        kp = int(np.median([r["num_keypoints"] for r in per_query[name]]))
        lines.append(f"| {name} | {s['median_s']:.2f} | {s['ratio_of_medians']:.2f} | "
                     + " | ".join(f"{100 * s['share'][k]:.0f}%" for k in STEPS)
                     + f" | {s['localized']}/{s['queries']} | {kp} |")
    meta = {"outputs": [str(o) for o in outputs], "dataset": str(dataset_dir), "queries": subset, "warmup": warmup,
            "seed": seed, "threads": torch.get_num_threads(), "device": str(device), "torch": torch.__version__,
            "loadavg_start": load_start, "loadavg_end": load_end, "checks": checks}
    table = "\n".join(lines + ["", f"{len(subset)} queries (seed {seed}, warm-up {warmup}), torch threads "
                                   f"{meta['threads']}, load average {load_start} -> {load_end}; success and inliers "
                                   f"of the Baseline rows as in the folders' logs: {checks}."])
    print(table)
    result = {"summary": summary, "table": table, "meta": meta, "per_query": per_query}
    if json_path is not None:
        provenance.write_text(Path(json_path), json.dumps(result, indent=1, default=float), report)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--outputs", type=Path, nargs="+", required=True, help="baseline folders, one per teacher")
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--num_queries", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    main(args.outputs, args.dataset, args.num_queries, args.seed, args.threads, args.json)
