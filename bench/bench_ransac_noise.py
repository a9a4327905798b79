"""How much of a row's accuracy is the PnP RANSAC's luck: every row localized again with other RANSAC seeds.

The pooled PnP of localize_inloc (and ours) runs a RANSAC of at most 10,000 trials on all the 2D-3D
correspondences of the k retrieved views, of which often only 1 - 5 % are inliers; which hypothesis it finds is
then partly chance, and a query can flip between right and wrong from one seed to the next. hloc leaves the seed
random (pycolmap's default), our pipelines fix it (``localize.confs["inloc"]["ransac_seed"]`` = 0) so that a run
repeats. This bench takes a finished ablation folder of :mod:`pipelines.rendernet` / :mod:`pipelines.synthetic`
(the baseline's files, the rows' virtual databases in ``OUT/virtual``, the checkpoints trained there) and
localizes each row again, nothing else changed, once per RANSAC seed, with our localize (the Baseline's steps
are our own, which match hloc's; see the README). It builds nothing: a row whose virtual database or checkpoint is
missing is an error. Results go to ``OUT/ransac-noise/`` (reused when rerun); the table gives, per row and floor,
the mean recall over the seeds with its [min - max], then each row's difference to the Baseline at the strictest
threshold, seed by seed.

    python -m bench.bench_ransac_noise --outputs OUT --dataset DATA --preset benchmark [--seeds 0 1 2 3]
        [--rows "Baseline" "VA (RenderNet)" "VA + PR (full RenderNet)"] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from hloc_rendernet import evaluate, localize, logger, provenance
from hloc_rendernet import virtual_views as vv
from hloc_rendernet.build_virtual_db import GEOMETRY_FILE
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.io import read_poses
from pipelines import inloc
from pipelines import rendernet as pipeline
from pipelines.synthetic import SETTINGS

DEFAULT_ROWS = pipeline.DEMO_ROWS


def checkpoints_of(outputs: Path, rows, given: dict | None = None) -> dict:
    """{checkpoint key: path} of what the rows need and ``given`` lacks, from the ablation folder;
    FileNotFoundError if one is absent."""
    out = {}
    for row in rows:
        spec = pipeline.ROWS[row]
        if spec.kind != "va" or spec.checkpoint in (given or {}):
            continue
        path = pipeline.trained_checkpoint(outputs, spec.checkpoint)
        if not path.exists():
            raise FileNotFoundError(f"row {row!r} needs the {spec.checkpoint} checkpoint, not in "
                                    f"{path.parent}: run the ablation (pipelines.synthetic --ablation) first")
        out[spec.checkpoint] = path
    return out


def check_virtual_database(outputs: Path, row: str):
    geometry = pipeline.row_dir(outputs, row) / GEOMETRY_FILE
    if not geometry.exists():
        raise FileNotFoundError(f"row {row!r} has no virtual database ({geometry} is missing): run the ablation "
                                "first; this bench only localizes again")


def localize_with_seed(dataset, files: dict, outputs: Path, row: str, checkpoints: dict, seed: int,
                       results: Path, virtual_conf: dict | None = None) -> Path:
    """The row's localization with RANSAC seed ``seed`` into results (kept if it was written with that seed and,
    for a PR row, the refinement conf the row uses now)."""
    logs = Path(f"{results}_logs.json")
    pr_row = pipeline.ROWS[row].pr
    refinement = pipeline.refinement_conf(files) if pr_row else None
    if results.exists() and logs.exists():
        written = json.loads(logs.read_text())
        hypotheses = pipeline.localization_conf(row)["hypotheses"]
        if (written["conf"].get("ransac_seed") == seed and written.get("refinement") == refinement
                and written["conf"].get("hypotheses", "pooled") == hypotheses):
            return results
        logger.info("%s was written with other settings: localizing again.", results.name)
        for path in (results, logs):  # ours (their records say so), replaced; a file not ours is refused here
            provenance.check_owned(path, "localize", "results file")
            provenance.remove(path)
    loc_conf = {"ransac_seed": seed}
    if pipeline.ROWS[row].kind == "stock":  # the stock Baseline: our localize with localize_inloc's pooled PnP
        return localize.main(dataset.root, files["pairs"], files["features"], files["matches"], results,
                             dataset=dataset, conf=loc_conf)
    return pipeline.localize_row(dataset, files, outputs, row, checkpoints, results, loc_conf=loc_conf,
                                 virtual_conf=virtual_conf)


def check_reproduces(pipeline_results: Path, results: Path, tol: float = 1e-6) -> bool | None:
    """With the pipeline's own seed, the bench must give the pipeline's poses (else it measures another setup);
    warns where they differ, None where the pipeline's file is absent or came from hloc's localize_inloc."""
    if not pipeline_results.exists():
        return None
    logs = Path(f"{pipeline_results}_logs.json")
    if logs.exists() and json.loads(logs.read_text()).get("backend") == "hloc.localize_inloc":
        logger.info("%s was localized by hloc's localize_inloc (its own RANSAC, no 0.5 px shift), not by our "
                    "localize: not compared with %s.", pipeline_results.name, results.name)
        return None
    ours, theirs = read_poses(results), read_poses(pipeline_results)
    differ = sorted(q for q in set(ours) | set(theirs)
                    if q not in ours or q not in theirs or np.abs(ours[q] - theirs[q]).max() > tol)
    if differ:
        logger.warning("%s differs from the pipeline's %s on %d queries (%s...): the folder's files changed since, "
                       "or the run used other settings.", results.name, pipeline_results.name, len(differ), differ[0])
    return not differ


def noise_table(evals: dict[str, dict[int, dict]], thresholds=evaluate.THRESHOLDS) -> str:
    """evals: {row: {seed: evaluate() output}} -> markdown: mean [min - max] recall over the seeds."""
    groups = evaluate.ordered_groups(e for per_seed in evals.values() for e in per_seed.values())
    thr = " / ".join(f"{t:g} m, {r:g}°" for t, r in thresholds)
    lines = ["| Method | seeds | " + " | ".join(f"{g} ({thr})" for g in groups) + " |",
             "|---|---|" + "---|" * len(groups)]
    for row, per_seed in evals.items():
        cells = []
        for g in groups:
            recall = np.array([e[g]["recall"] for e in per_seed.values()])  # (seeds, thresholds)
            cells.append(" / ".join(f"{m:.1f} [{lo:.1f}-{hi:.1f}]"
                                    for m, lo, hi in zip(recall.mean(0), recall.min(0), recall.max(0))))
        lines.append(f"| {row} | {len(per_seed)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def difference_table(evals: dict[str, dict[int, dict]], reference: str = "Baseline") -> str:
    """Each row minus the reference at the strictest threshold, per floor and seed (points)."""
    ref = evals[reference]
    groups = evaluate.ordered_groups(ref.values())
    seeds = sorted(ref)
    lines = [f"| Method − {reference} at the strictest threshold | " + " | ".join(groups) + " |",
             "|---|" + "---|" * len(groups)]
    for row, per_seed in evals.items():
        if row == reference:
            continue
        cells = []
        for g in groups:
            diffs = [per_seed[s][g]["recall"][0] - ref[s][g]["recall"][0] for s in seeds if s in per_seed]
            cells.append(" ".join(f"{d:+.1f}" for d in diffs) + f" (mean {np.mean(diffs):+.1f})")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(outputs: Path, dataset_dir: Path, seeds=(0, 1, 2, 3), rows=DEFAULT_ROWS, gt: Path | None = None,
         json_path: Path | None = None, dataset=None, checkpoints: dict | None = None,
         virtual_conf: dict | None = None, **settings) -> dict:
    """Localize the rows once per RANSAC seed; returns {"evals": {row: {seed: evaluation}}, "table", "differences"}.

    checkpoints: {"pretrain" | "finetune" | "render_image": path} where the run was given its networks (default:
    those it trained in OUTPUTS); virtual_conf: the virtual views conf the run was given (its virtual databases are
    reused, and refused if built otherwise); settings: local, global_, matcher, num_retrieved, resize_max of the
    run."""
    outputs, dataset_dir = Path(outputs), Path(dataset_dir)
    report = provenance.report_record(json_path, "bench_ransac_noise")  # a file not ours: refused before the work
    unknown = [r for r in rows if r not in pipeline.ROWS]
    if unknown:
        raise ValueError(f"unknown rows {unknown} (known: {list(pipeline.ROWS)})")
    if "Baseline" not in rows:
        rows = ("Baseline", *rows)  # the differences need it
    gt = inloc.find_gt(dataset_dir, gt)
    if gt is None:
        raise FileNotFoundError(f"no ground-truth poses for {dataset_dir} (query_poses.txt): nothing to measure")
    missing = {k: str(v) for k, v in (checkpoints or {}).items() if not Path(v).exists()}
    if missing:
        raise FileNotFoundError(f"checkpoints not found: {missing}")
    checkpoints = {**checkpoints_of(outputs, rows, given=checkpoints or {}), **(checkpoints or {})}
    for row in rows:
        if pipeline.ROWS[row].kind == "va":
            check_virtual_database(outputs, row)
    dataset = dataset or InLocDataset(dataset_dir, cache_dir=outputs)
    files = pipeline.database_files(dataset, outputs, **{k: v for k, v in settings.items() if v is not None})
    truth = read_poses(gt)
    out_dir = outputs / "ransac-noise"
    out_dir.mkdir(exist_ok=True)
    evals: dict[str, dict[int, dict]] = {}
    for row in rows:
        for seed in seeds:
            logger.info("Row %r, RANSAC seed %d.", row, seed)
            results = localize_with_seed(dataset, files, outputs, row, checkpoints, seed,
                                         out_dir / f"{pipeline.row_slug(row)}-seed{seed}.txt", virtual_conf)
            evals.setdefault(row, {})[seed] = evaluate.evaluate(read_poses(results), truth)
            if seed == localize.confs["inloc"]["ransac_seed"]:
                check_reproduces(pipeline.results_path(files, outputs, row), results)
    table, differences = noise_table(evals), difference_table(evals)
    print(table, differences, sep="\n\n")
    if json_path is not None:
        provenance.write_text(Path(json_path), json.dumps({"seeds": list(seeds), "evals": evals}, indent=1), report)
    return {"evals": evals, "table": table, "differences": differences}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--gt", type=Path, help="ground-truth poses (default: DATASET/query_poses.txt)")
    parser.add_argument("--preset", choices=sorted(SETTINGS),
                        help="the synthetic preset the folder was run with (its resize_max and num_retrieved)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--rows", nargs="+", choices=list(pipeline.ROWS), default=list(DEFAULT_ROWS))
    parser.add_argument("--checkpoint", type=Path, help="the fine-tuned RenderNet the run was given, if it "
                        "did not train its own")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core box)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--outputs", type=Path, required=True, help="the ablation folder")
    parser.add_argument("--local", help=f"local features conf of the run (default {inloc.DEFAULTS['local']})")
    parser.add_argument("--global", dest="global_", help=f"its global conf (default {inloc.DEFAULTS['global']})")
    parser.add_argument("--matcher", help=f"its matcher conf (default {inloc.DEFAULTS['matcher']})")
    parser.add_argument("--num_retrieved", type=int, help="default: the preset's, else pipelines.inloc's")
    parser.add_argument("--resize_max", type=int, help="default: the preset's, else the local conf's")
    parser.add_argument("--virtual_conf", type=Path, help="the virtual views YAML the run was given, if any")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    settings = {**SETTINGS.get(args.preset, {}),
                **{k: v for k, v in dict(local=args.local, global_=args.global_, matcher=args.matcher,
                                         num_retrieved=args.num_retrieved, resize_max=args.resize_max).items()
                   if v is not None}}
    main(args.outputs, args.dataset, args.seeds, args.rows, args.gt, args.json,
         checkpoints={"finetune": args.checkpoint} if args.checkpoint else None,
         virtual_conf=vv.load_conf(args.virtual_conf) if args.virtual_conf else None, **settings)
