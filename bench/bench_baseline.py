"""Time per image / pair / query of the baseline's steps on this machine.

Runs each step's own ``main`` on a subset of a generated building (fresh output files in a
temporary folder, so nothing is skipped as already done) and prints a markdown table with the
image sizes used. Seeded subset; the first image of each step is a warm-up and not timed.

    python -m bench.bench_baseline [--preset demo] [--seed 0] [--num_db 24] [--num_queries 6]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hloc_rendernet import extract_features, extract_global, io, localize, match_features, pairs_from_retrieval
from hloc_rendernet.datasets import synthetic
from hloc_rendernet.datasets.inloc import InLocDataset, image_size
from pipelines.synthetic import SETTINGS


def timed(fn, *args, **kwargs) -> float:
    start = time.perf_counter()
    fn(*args, **kwargs)
    return time.perf_counter() - start


def main(preset: str, seed: int, data: Path, num_db: int, num_queries: int, num_retrieved: int):
    synthetic.main(data, preset=preset, seed=seed)
    dataset = InLocDataset(data)
    rng = np.random.default_rng(0)
    db = sorted(rng.choice(dataset.database_names(), num_db + 1, replace=False).tolist())
    queries = sorted(rng.choice(dataset.query_names(), num_queries + 1, replace=False).tolist())
    resize_max = SETTINGS[preset]["resize_max"]
    local_conf = extract_features.with_resize_max(extract_features.confs["xfeat"], resize_max)
    db_size, q_size = image_size(dataset.image_path(db[0])), image_size(dataset.image_path(queries[0]))
    q_scale = resize_max / max(q_size)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        feats = tmp / "feats.h5"
        # warm-up on one image of each kind, then time the rest
        extract_features.main(local_conf, data, feature_path=feats, image_list=[db[0], queries[0]])
        t = timed(extract_features.main, local_conf, data, feature_path=feats, image_list=db[1:])
        rows.append(("local features (XFeat), database", f"{db_size[0]}x{db_size[1]}", t / num_db, "image"))
        t = timed(extract_features.main, local_conf, data, feature_path=feats, image_list=queries[1:])
        rows.append(("local features (XFeat), query", f"{q_size[0]}x{q_size[1]} -> "
                     f"{round(q_size[0] * q_scale)}x{round(q_size[1] * q_scale)}", t / num_queries, "image"))
        for name in ("vlad", "gem"):
            t = timed(extract_global.main, extract_global.confs[name], data, tmp, db_list=db, query_list=queries,
                      local_features=feats, global_path=tmp / f"global-{name}.h5")
            rows.append((f"global ({name}), fit on {len(db)} db + apply", "as local", t / (len(db) + len(queries)),
                         "image"))
        pairs = tmp / "pairs.txt"
        pairs_from_retrieval.main(tmp / "global-vlad.h5", pairs, num_retrieved, query_list=queries, db_list=db)
        n_pairs = len(io.parse_pairs(pairs))
        warm_pair = tmp / "warm-pair.txt"
        io.write_pairs(warm_pair, [(queries[0], db[0])])
        for name in ("NN-mutual", "lighterglue"):
            match_features.main(match_features.confs[name], warm_pair, feats, matches=tmp / f"warm-{name}.h5")
            t = timed(match_features.main, match_features.confs[name], pairs, feats, matches=tmp / f"m-{name}.h5")
            rows.append((f"matching ({name})", f"{local_conf['model']['max_keypoints']} kp max", t / n_pairs, "pair"))
        results = tmp / "results.txt"
        localize.main(data, pairs, feats, tmp / "m-NN-mutual.h5", results, dataset=dataset)
        logs = json.loads(Path(f"{results}_logs.json").read_text())["loc"]
        per_query = [v["time_s"] for v in logs.values()]
        rows.append((f"2D-3D + PnP ({num_retrieved} retrieved, NN-mutual)", "query", float(np.mean(per_query)),
                     "query"))
    print(f"\nBaseline step timings: preset {preset}, seed {seed}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    print("| step | image size | time | per |")
    print("|---|---|---|---|")
    for step, size, t, per in rows:
        print(f"| {step} | {size} | {1000 * t:.0f} ms | {per} |")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="demo", choices=sorted(synthetic.INLOC_PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, help="dataset dir (default outputs/{preset}-{seed}/dataset)")
    parser.add_argument("--num_db", type=int, default=24)
    parser.add_argument("--num_queries", type=int, default=6)
    parser.add_argument("--num_retrieved", type=int, default=10)
    args = parser.parse_args()
    data = args.data or Path(f"outputs/{args.preset}-{args.seed}/dataset")
    main(args.preset, args.seed, data, args.num_db, args.num_queries, args.num_retrieved)
