"""The InLoc pipeline on any InLoc-layout directory (the real dataset or a generated one).

extract local features (queries + database) -> global descriptors -> retrieval pairs ->
matching -> localization (per-pixel 3D + PnP) -> evaluation where ground truth exists,
otherwise a results file for visuallocalization.net.

    python -m pipelines.inloc --dataset DIR --outputs OUT [--gt FILE] [--backend auto|hloc|own]

Backends (:func:`hloc_rendernet.backends.get_steps`): ``hloc`` runs hloc's own extract_features,
pairs_from_retrieval, match_features and localize_inloc (the stock baseline) with our confs registered;
``own`` runs this package's equivalents, which write the same files; ``auto`` (default) is hloc where
it is importable.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from hloc_rendernet import backends, evaluate, extract_features, extract_global, filenames, logger, match_features
from hloc_rendernet.datasets.inloc import InLocDataset

DEFAULTS = {
    "local": "xfeat",
    "global": "vlad",
    "matcher": "NN-mutual",
    "num_retrieved": 40,  # the paper's and hloc's InLoc setting
}


@dataclass(frozen=True)
class Baseline:
    """What :func:`run` made: ``files`` (the real database's hloc files: ``features``, ``global_features``,
    ``global_model`` (its fitted model), ``pairs``, ``matches`` and the Baseline's ``results``; the settings
    ``local``, ``global``, ``matcher``, ``num_retrieved``; ``db_names``, ``query_names``), and ``evaluation``
    (:func:`hloc_rendernet.evaluate.main`'s, None without ground truth)."""

    files: dict
    evaluation: dict | None


def find_gt(dataset_dir: Path, gt: Path | None) -> Path | None:
    """The ground-truth file to evaluate against: the given one, or query_poses.txt in the dataset."""
    if gt is not None:
        if not Path(gt).exists():
            raise FileNotFoundError(f"ground-truth file not found: {gt}")
        return Path(gt)
    candidate = Path(dataset_dir) / "query_poses.txt"
    return candidate if candidate.exists() else None


def local_conf(local: str, resize_max: int | None = None, backend: str = "own") -> dict:
    """The local features conf named ``local`` (ours; on the hloc backend also hloc's), with resize_max."""
    if local not in extract_features.confs and backend == "hloc":
        from hloc import extract_features as h_extract
        if local in h_extract.confs:
            return extract_features.with_resize_max(h_extract.confs[local], resize_max)
    if local not in extract_features.confs:
        raise KeyError(f"Unknown local features conf {local!r} (ours: {sorted(extract_features.confs)}"
                       + ("" if backend == "hloc" else "; hloc's need --backend hloc") + ")")
    return extract_features.with_resize_max(extract_features.confs[local], resize_max)


def run(dataset_dir: Path, outputs: Path, gt: Path | None = None, local: str = DEFAULTS["local"],
        global_: str = DEFAULTS["global"], matcher: str = DEFAULTS["matcher"],
        num_retrieved: int = DEFAULTS["num_retrieved"], resize_max: int | None = None,
        row: str = "Baseline", backend: str | None = "auto", thresholds: str = evaluate.DEFAULT_THRESHOLDS,
        strict: bool = False, overwrite: bool = False) -> Baseline:
    """Run the baseline; returns its files and evaluation (:class:`Baseline`; the evaluation None without ground
    truth), so that the RenderNet pipeline builds on these files without running a step again.

    resize_max: override the local features' resize (images larger than this are downscaled);
    choose it so that the queries' focal length in pixels is close to the database images'.
    backend: 'hloc', 'own' or 'auto' (None: auto), see the module docstring.
    thresholds, strict: the evaluation's (:func:`hloc_rendernet.evaluate.main`).
    overwrite: replace outputs of ours made with other options or inputs (their provenance records differ); files
    with a matching record are reused, files without our record are never touched (see the README).
    """
    dataset_dir, outputs = Path(dataset_dir), Path(outputs)
    outputs.mkdir(parents=True, exist_ok=True)
    steps = backends.get_steps(backend or "auto")
    dataset = InLocDataset(dataset_dir, cache_dir=outputs)
    db_names, query_names = dataset.database_names(), dataset.query_names()
    logger.info("%d database images, %d queries in %s; %s steps.", len(db_names), len(query_names), dataset_dir,
                steps.backend)
    gt = find_gt(dataset_dir, gt)

    lconf = local_conf(local, resize_max, steps.backend)
    features = steps.extract_local(lconf, dataset_dir, outputs, image_list=query_names + db_names,
                                   overwrite=overwrite)
    global_feats = steps.extract_global(global_, dataset_dir, outputs, db_list=db_names, query_list=query_names,
                                        local_features=features, local_conf=lconf, overwrite=overwrite)
    pairs = filenames.pairs(outputs, global_, num_retrieved)
    steps.pairs_from_retrieval(global_feats, pairs, num_retrieved, query_list=query_names, db_list=db_names,
                               overwrite=overwrite)
    matches = steps.match(matcher, pairs, features, outputs,
                          matches=filenames.matches(outputs, local, matcher, pairs), overwrite=overwrite)
    results = filenames.results(outputs, local, matcher, global_, num_retrieved, "baseline")
    steps.localize_baseline(dataset_dir, pairs, features, matches, results, dataset=dataset,
                            conf={"fallback_to_retrieved": gt is None}, overwrite=overwrite)  # reused if made so
    files = {"features": Path(features), "global_features": Path(global_feats),
             "global_model": filenames.global_model(global_feats), "pairs": pairs, "matches": Path(matches),
             "results": results, "db_names": db_names, "query_names": query_names, "local": local,
             "global": global_, "matcher": matcher, "num_retrieved": num_retrieved}
    if gt is None:
        logger.info("No ground truth: submit %s to visuallocalization.net.", results)
        return Baseline(files, None)
    return Baseline(files, evaluate.main(results, gt, name=row, json_path=outputs / "eval.json",
                                         thresholds=thresholds, strict=strict, overwrite=overwrite))


def add_arguments(parser: argparse.ArgumentParser, outputs_required: bool = True) -> argparse.ArgumentParser:
    """The options shared by the InLoc and the synthetic pipelines (confs: ours; hloc's with --backend hloc)."""
    parser.add_argument("--outputs", type=Path, required=outputs_required)
    parser.add_argument("--local", default=DEFAULTS["local"],
                        help=f"local features conf (ours: {', '.join(sorted(extract_features.confs))})")
    parser.add_argument("--global", dest="global_", default=DEFAULTS["global"],
                        help=f"global descriptor conf (ours: {', '.join(sorted(extract_global.confs))})")
    parser.add_argument("--matcher", default=DEFAULTS["matcher"],
                        help=f"matcher conf (ours: {', '.join(sorted(match_features.confs))})")
    parser.add_argument("--num_retrieved", type=int, default=DEFAULTS["num_retrieved"])
    parser.add_argument("--resize_max", type=int, help="override the local features' resize_max")
    parser.add_argument("--backend", choices=backends.BACKENDS,
                        help="hloc's own steps, ours, or auto (default): hloc where it is importable")
    parser.add_argument("--thresholds", choices=sorted(evaluate.THRESHOLD_SETS), default=evaluate.DEFAULT_THRESHOLDS,
                        help="inloc: InLoc's (0.25 m, 10°) / (0.5 m, 10°) / (1 m, 10°) (default); paper: the "
                             "paper's printed (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°), Aachen's")
    parser.add_argument("--strict", action="store_true",
                        help="results of queries the ground truth lacks are an error (default: a warning)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace outputs of ours made with other options or inputs (never a file without our "
                        "provenance record)")
    return parser


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="InLoc-layout dataset root")
    parser.add_argument("--gt", type=Path, help="ground-truth poses (default: DATASET/query_poses.txt if present)")
    args = add_arguments(parser).parse_args()
    run(args.dataset, args.outputs, args.gt, args.local, args.global_, args.matcher, args.num_retrieved,
        args.resize_max, backend=args.backend, thresholds=args.thresholds, strict=args.strict,
        overwrite=args.overwrite)
