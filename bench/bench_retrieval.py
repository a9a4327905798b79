"""Retrieval recall of the offline global teachers on a generated building.

A retrieved database view is *right* for a query when it sees at least ``--min_overlap`` of
the query's pixels (the generator's ``query_overlaps.txt``, computed from exact depth).
Recall@k: the share of queries with a right view among their top k.

    python -m bench.bench_retrieval --preset benchmark --seed 0 --outputs outputs/benchmark-0
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

from hloc_rendernet import extract_features, extract_global, pairs_from_retrieval
from hloc_rendernet.datasets import synthetic
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.evaluate import floor_of
from hloc_rendernet.io import parse_retrieval
from pipelines.synthetic import SETTINGS

KS = (1, 5, 10, 20, 40)


def read_overlaps(path: Path, min_overlap: float) -> dict[str, set[str]]:
    """{query: {database views that see at least min_overlap of it}}."""
    right = defaultdict(set)
    for line in Path(path).read_text().splitlines():
        q, r, overlap = line.split()
        if float(overlap) >= min_overlap:
            right[q].add(r)
    return right


def recall_at_k(retrieval: dict[str, list[str]], right: dict[str, set[str]], queries: list[str],
                ks=KS) -> dict[str, list[float]]:
    """Recall (%) at each k, per floor and overall."""
    groups = defaultdict(list)
    for q in queries:
        ranks = [i for i, r in enumerate(retrieval.get(q, [])) if r in right.get(q, ())]
        first = ranks[0] if ranks else float("inf")
        groups["all"].append(first)
        groups[floor_of(q) or "other"].append(first)
    return {g: [100.0 * sum(f < k for f in firsts) / len(firsts) for k in ks]
            for g, firsts in sorted(groups.items(), key=lambda kv: (kv[0] == "all", kv[0]))}


def main(dataset_dir: Path, outputs: Path, global_confs=("gem", "vlad"), min_overlap: float = 0.2,
         resize_max: int | None = None):
    dataset = InLocDataset(dataset_dir)
    db, queries = dataset.database_names(), dataset.query_names()
    local_conf = extract_features.with_resize_max(extract_features.confs["xfeat"], resize_max)
    features = extract_features.main(local_conf, dataset_dir, outputs, image_list=queries + db)
    right = read_overlaps(dataset_dir / "query_overlaps.txt", min_overlap)
    rows = {}
    for name in global_confs:
        descriptors = extract_global.main(extract_global.confs[name], dataset_dir, outputs, db_list=db,
                                          query_list=queries, local_features=features)
        pairs = outputs / f"pairs-query-{name}{max(KS)}.txt"
        pairs_from_retrieval.main(descriptors, pairs, max(KS), query_list=queries, db_list=db)
        rows[name] = recall_at_k(parse_retrieval(pairs), right, queries)
    no_right = sum(not right.get(q) for q in queries)
    print(f"\nRetrieval recall (%) at k = {', '.join(map(str, KS))}; right view = overlap >= {min_overlap:g};"
          f" {len(queries)} queries ({no_right} without any right view), {len(db)} database images")
    groups = list(next(iter(rows.values())))
    print("| global teacher | " + " | ".join(groups) + " |")
    print("|---|" + "---|" * len(groups))
    for name, res in rows.items():
        print(f"| {name} | " + " | ".join(" / ".join(f"{x:.0f}" for x in res[g]) for g in groups) + " |")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="benchmark", choices=sorted(synthetic.INLOC_PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, help="dataset dir (default OUTPUTS/dataset)")
    parser.add_argument("--outputs", type=Path, required=True)
    parser.add_argument("--min_overlap", type=float, default=0.2)
    args = parser.parse_args()
    data = args.data or args.outputs / "dataset"
    synthetic.main(data, preset=args.preset, seed=args.seed)
    main(data, args.outputs, min_overlap=args.min_overlap, resize_max=SETTINGS[args.preset]["resize_max"])
