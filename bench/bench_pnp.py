"""The PnP of one finished row under conf variants, interleaved query by query: time, poses and accuracy.

On an outputs folder where a row was localized with our localize (its ``*_logs.json`` names the features, matches,
pairs and virtual geometry it used), every ``--every``-th query is localized again under each variant in turn
(the order rotating from query to query, so that load drifts hit every variant alike), with the row's own conf
updated by the variant. PR is not run: this is the coarse PnP (for a PR row, its coarse pose). Printed per
variant: median and total seconds per query (``localize_query``: 2D-3D + PnP), the ratio to the first variant,
the queries whose pose equals the first variant's (1e-6 in every matrix entry), and the recall per floor at
InLoc's thresholds over the queries run, where the dataset has ground truth.

    python -m bench.bench_pnp --outputs OUT --row "Baseline (per-view hypotheses)" \\
        --variants '{"per_view_min_inlier_ratio": null}' '{"per_view_min_inlier_ratio": 0.2}' [--every 4] [--json F]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hloc_rendernet import evaluate, filenames, localize, logger, provenance
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.io import FormatError, open_h5, parse_retrieval, read_poses, require_file

from .bench_va import row_logs


def run(outputs: Path, row: str, variants: list[dict], every: int = 1, dataset_dir: Path | None = None) -> dict:
    """{"dataset", "queries": [...], "variants": [{"variant", "seconds" (per query), "poses", "success"}]} of the
    row's PnP (dataset_dir: default OUT/dataset)."""
    logs_path = row_logs(outputs, row)
    if logs_path is None:
        raise FileNotFoundError(f"no results logs of row {row!r} in {outputs} (InLoc_*_<row>.txt_logs.json)")
    logs = json.loads(require_file(logs_path, "results logs").read_text())
    missing = [k for k in ("features", "matches", "retrieval", "conf") if k not in logs]
    if missing:
        raise FormatError(f"results logs {logs_path} lack {missing}: not written by our localize")
    dataset_dir = Path(dataset_dir) if dataset_dir is not None else Path(outputs) / "dataset"
    dataset = InLocDataset(dataset_dir, cache_dir=outputs)
    pairs = parse_retrieval(Path(logs["retrieval"]))
    queries = sorted(pairs)[::every]
    geometry = logs.get("virtual_geometry")
    features = Path(logs["features"])
    db3d = localize.Database3D(dataset.world_xyz, Path(geometry) if geometry else None,
                               filenames.points3d(features))
    out = [{"variant": v, "seconds": {}, "poses": {}, "success": {}} for v in variants]
    with open_h5(features, what="features file") as ff, open_h5(Path(logs["matches"]), what="matches file") as fm:
        for i, query in enumerate(tqdm(queries, desc="bench_pnp")):
            camera = dataset.query_camera(query)
            for j in np.roll(np.arange(len(variants)), -i):  # rotating order
                conf = {**logs["conf"], **variants[j]}
                log = localize.localize_query(query, camera, pairs[query], db3d, ff, fm, conf)
                out[j]["seconds"][query] = log["time_s"]
                out[j]["success"][query] = bool(log["success"])
                if log["success"]:
                    out[j]["poses"][query] = log["cam_from_world"]
    db3d.close()
    return {"row": row, "logs": str(logs_path), "dataset": str(dataset_dir), "queries": queries, "variants": out}


def table(res: dict, gt: dict | None) -> str:
    first = res["variants"][0]
    base = np.median(list(first["seconds"].values()))
    lines = ["| variant | s / query (median) | total s | x first | same pose as first | localized | "
             "recall at InLoc's thresholds, per floor |", "|---|---|---|---|---|---|---|"]
    for v in res["variants"]:
        secs = np.array(list(v["seconds"].values()))
        same = sum(q in v["poses"] and q in first["poses"] and np.allclose(v["poses"][q], first["poses"][q],
                                                                            atol=1e-6, rtol=0)
                   or (q not in v["poses"] and q not in first["poses"]) for q in res["queries"])
        recall = "-"
        if gt is not None:  # over the queries run only: evaluate's rule on their ground truth
            run_gt = {Path(q).name: gt[Path(q).name] for q in res["queries"] if Path(q).name in gt}
            scores = evaluate.evaluate(v["poses"], run_gt, "inloc")
            recall = ", ".join(f"{group} " + "/".join(f"{r:.1f}" for r in scores[group]["recall"])
                               for group in evaluate.ordered_groups([scores]))
        lines.append(f"| `{json.dumps(v['variant'])}` | {np.median(secs):.2f} | {secs.sum():.1f} | "
                     f"{np.median(secs) / base:.2f} | {same} / {len(res['queries'])} | "
                     f"{sum(v['success'].values())} | {recall} |")
    return "\n".join(lines)


def main(outputs: Path, row: str, variants: list[dict], every: int = 1, dataset_dir: Path | None = None,
         json_path: Path | None = None) -> dict:
    if not variants:
        raise ValueError("give at least one variant (a JSON dict of localize conf keys)")
    unknown = sorted({k for v in variants for k in v} - set(localize.confs["inloc"]))
    if unknown:
        known = sorted(localize.confs["inloc"])
        raise ValueError(f"unknown localize conf keys {unknown} in --variants (known: {known})")
    rec = None
    if json_path is not None:
        rec = provenance.make_record("bench_pnp", {"row": row, "variants": variants, "every": every},
                                     {"outputs": str(Path(outputs).resolve())})
        provenance.prepare(Path(json_path), rec, overwrite=True, what="bench_pnp report")
    res = run(outputs, row, variants, every, dataset_dir)
    gt_path = Path(res["dataset"]) / "query_poses.txt"
    gt = {Path(k).name: v for k, v in read_poses(gt_path).items()} if gt_path.exists() else None
    text = table(res, gt)
    logger.info("PnP of row %r under %d variants on %d queries (every %d-th).", row, len(variants),
                len(res["queries"]), every)
    print(text)
    if json_path is not None:
        serial = {**res, "variants": [{**v, "poses": {q: T.tolist() for q, T in v["poses"].items()}}
                                      for v in res["variants"]], "table": text}
        provenance.write_text(Path(json_path), json.dumps(serial, indent=1), rec)
    return res


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--outputs", type=Path, required=True)
    parser.add_argument("--row", default="Baseline (per-view hypotheses)")
    parser.add_argument("--variants", nargs="+", type=json.loads, required=True,
                        help="JSON dicts of localize conf keys, each over the row's own conf")
    parser.add_argument("--every", type=int, default=1, help="every N-th query (sorted by name)")
    parser.add_argument("--data", type=Path, default=None, help="the dataset (default OUT/dataset)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    main(args.outputs, args.row, args.variants, args.every, args.data, args.json)
