"""hloc's InLoc pipeline with RenderNet's steps: hloc's own calls for the baseline, retrieval and matching, ours for
the virtual database, VA and PR (:mod:`hloc_rendernet.hloc_va`). The script of docs/hloc.md, as a file.

    python -m pipelines.hloc_script --dataset DIR --outputs OUT --checkpoint CKPT [--teacher xfeat]
        [--local xfeat] [--matcher rendernet-NN-mutual] [--num_retrieved 40] [--resize_max 640]

Rows (results files in OUT, evaluated into OUT/eval.json where the dataset has ground truth): ``Baseline`` (hloc's
localize_inloc, pycolmap's RANSAC seeded as the pipelines seed it), ``Baseline (per-view hypotheses)`` (our
localize with the VA rows' PnP on the same files), ``VA (RenderNet)`` and ``VA + PR (full RenderNet)``: the demo
rows of :mod:`pipelines.synthetic`. Needs hloc (docs/hloc.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(dataset: Path, outputs: Path, checkpoint: Path, teacher: str = "xfeat", local: str | dict = "xfeat",
         matcher: str = "rendernet-NN-mutual", num_retrieved: int = 40, resize_max: int | None = None,
         gt: Path | None = None, va_conf: dict | None = None, global_: str | dict = "vlad", dataset_obj=None) -> dict:
    """The four rows; returns {row: results path}. local: an hloc extract_features conf name (ours registered) or
    conf; matcher: an hloc match_features conf name; global_: our extract_global conf (name or dict); va_conf:
    over ``hloc_va.confs["rendernet"]``; dataset_obj: an InLocDataset-like object for ``dataset`` (default:
    InLocDataset(dataset, cache_dir=outputs))."""
    from hloc import extract_features, localize_inloc, match_features, pairs_from_retrieval

    from hloc_rendernet import evaluate, hloc_plugin, hloc_va
    from hloc_rendernet.extract_features import with_resize_max
    from hloc_rendernet import localize as our_localize
    from hloc_rendernet.datasets.inloc import InLocDataset
    from hloc_rendernet.hloc_localize import seeded_ransac

    hloc_plugin.register()  # our models and confs into hloc's tables; idempotent
    dataset, outputs = Path(dataset), Path(outputs)
    ds = dataset_obj if dataset_obj is not None else InLocDataset(dataset, cache_dir=outputs)
    db, queries = ds.database_names(), ds.query_names()
    feature_conf = with_resize_max(extract_features.confs[local] if isinstance(local, str) else local, resize_max)
    matcher_conf = match_features.confs[matcher]
    loc_pairs = outputs / f"pairs-query-vlad{num_retrieved}.txt"
    va_pairs = outputs / f"pairs-query-va-vlad{num_retrieved}.txt"
    results = {row: outputs / f"InLoc_hloc_{name}.txt" for row, name in (
        ("Baseline", "baseline"), ("Baseline (per-view hypotheses)", "baseline-per-view"),
        ("VA (RenderNet)", "va"), ("VA + PR (full RenderNet)", "va-pr"))}

    # hloc's baseline: local features, the global model fitted on the database (ours) applied by hloc, retrieval,
    # matching, localize_inloc
    feature_path = extract_features.main(feature_conf, dataset, outputs, image_list=queries + db)
    global_conf, _, _ = hloc_plugin.fit_global(global_, dataset, db, local_features=feature_path, export_dir=outputs,
                                               local_conf=feature_conf)
    global_path = extract_features.main(global_conf, dataset, outputs, image_list=queries + db)
    pairs_from_retrieval.main(global_path, loc_pairs, num_matched=num_retrieved, query_list=queries, db_list=db)
    match_path = match_features.main(matcher_conf, loc_pairs, feature_conf["output"], outputs)
    hloc_va.check_matched(loc_pairs, match_path, skip_matches=10)  # localize_inloc's crash, named beforehand
    with seeded_ransac(0):  # localize_inloc leaves pycolmap's RANSAC unseeded
        localize_inloc.main(dataset, loc_pairs, feature_path, match_path, results["Baseline"], skip_matches=10)
    # the control: the same files, the VA rows' PnP
    our_localize.main(dataset, loc_pairs, feature_path, match_path, results["Baseline (per-view hypotheses)"],
                      dataset=ds, conf=hloc_va.VA_LOCALIZATION)

    # RenderNet: the virtual database in copies of hloc's files, retrieval over real and virtual views by hloc's
    # pairs_from_retrieval, the new pairs matched by hloc's match_features into a copy of the baseline's matches
    # (the baseline's file, which its results name, never changes), VA, PR
    conf = {**hloc_va.confs["rendernet"], "teacher": teacher, "checkpoint": str(checkpoint), **(va_conf or {})}
    vdb = hloc_va.build_virtual_db(conf, ds, feature_path, global_path, outputs, matches=match_path)
    retrieval = hloc_va.retrieval_descriptors(vdb, queries, num_matched=num_retrieved)
    pairs_from_retrieval.main(retrieval, va_pairs, num_matched=num_retrieved, query_list=queries,
                              db_list=vdb["db_names"])
    va_matches = match_features.main(matcher_conf, va_pairs, vdb["features"], matches=vdb["matches"])
    hloc_va.localize(conf, ds, va_pairs, vdb, va_matches, results["VA (RenderNet)"])
    hloc_va.localize(conf, ds, va_pairs, vdb, va_matches, results["VA + PR (full RenderNet)"],
                     refine_matcher=matcher_conf)

    gt = gt if gt is not None else (dataset / "query_poses.txt" if (dataset / "query_poses.txt").exists() else None)
    if gt is not None:
        evals = {row: evaluate.main(path, gt, name=row, json_path=outputs / "eval.json", overwrite=True)
                 for row, path in results.items()}
        print(evaluate.markdown_table(evals))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="InLoc-layout dataset root")
    parser.add_argument("--outputs", type=Path, required=True)
    parser.add_argument("--checkpoint", type=Path, required=True, help="RenderNet checkpoint (fine-tuned)")
    parser.add_argument("--teacher", default="xfeat", help="the local features' hloc conf / teacher name")
    parser.add_argument("--local", default="xfeat", help="hloc extract_features conf of the local features")
    parser.add_argument("--matcher", default="rendernet-NN-mutual", help="hloc match_features conf")
    parser.add_argument("--num_retrieved", type=int, default=40)
    parser.add_argument("--resize_max", type=int)
    parser.add_argument("--gt", type=Path, help="ground truth (default: DATASET/query_poses.txt if present)")
    args = parser.parse_args()
    main(args.dataset, args.outputs, args.checkpoint, args.teacher, args.local, args.matcher, args.num_retrieved,
         args.resize_max, args.gt)
