"""An ablation output folder for the benches of bench/device_check.sh, made quickly with the pipeline's own steps.

What :mod:`bench.bench_localization` and :mod:`bench.bench_rendernet` read: the real database's hloc files
(:func:`pipelines.rendernet.database_files`: local features, the fitted global model and global features,
retrieval pairs, matches; ``feats-xfeat-n4096-r{resize_max}.h5``, bench_rendernet's name at the default 640)
and the VA + PR row's virtual database and localization (:func:`pipelines.rendernet.run_row`), with an
*untrained* RenderNet (``bench_rendernet.untrained_checkpoint``: the cost does not depend on the weights, and
training is timed apart by bench_train) instead of the pipeline's trained one, and the cutout poses recovered
in ``--workers`` processes. The dataset is a generated preset (``--preset``, into OUTPUTS/source-dataset) or
``--dataset``; ``--floors`` / ``--level_only`` / ``--max_queries`` make OUTPUTS/dataset a subset of it (a tree
of symbolic links: InLoc's layout, so that the benches' own ``InLocDataset`` sees the same database), else
OUTPUTS/dataset links to it. Writes OUTPUTS/prepare.json (what was made, seconds per step).

    python -m bench.device_prepare --outputs OUT [--preset tiny|demo] [--dataset DIR] [--floors DUC1]
        [--level_only] [--max_queries N] [--num_retrieved K] [--virtual_yaws 0 120 240] [--workers W]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from hloc_rendernet import logger
from hloc_rendernet import virtual_views as vv
from hloc_rendernet.datasets import synthetic
from hloc_rendernet.datasets.inloc import InLocDataset, parse_cutout_name
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from pipelines import rendernet as pipeline
from pipelines.inloc import find_gt

PR_ROW = "VA + PR (full RenderNet)"
ROOT_FILES = ("queries_with_intrinsics.txt", "query_poses.txt")


def _link(src: Path, dst: Path):
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists():
        dst.symlink_to(src.resolve())


def subset_dataset(src: Path, dst: Path, floors=None, level_only: bool = False, max_queries: int | None = None):
    """dst: an InLoc-layout tree of links to the cutouts (+ XYZcut .mat) of ``floors`` (at pitch 0 only with
    ``level_only``), their scans' alignments, the queries of those floors (``max_queries`` per floor) and the
    root text files of src. Returns dst."""
    full = InLocDataset(src)
    floors = list(floors) if floors else full.floors()
    names = [n for n in full.database_names(floors) if not level_only or parse_cutout_name(n).pitch == 0]
    if not names:
        raise ValueError(f"{src}: no cutout of floors {floors}{' at pitch 0' if level_only else ''}")
    for n in names:
        _link(full.image_path(n), dst / n)
        _link(full.mat_path(n), dst / (n + ".mat"))
        _link(full.alignment_path(n), dst / full.alignment_path(n).relative_to(full.root))
    per_floor: dict[str, int] = {}
    for q in full.query_names():
        floor = next((f for f in floors if Path(q).name.startswith(f"{f}_")), None)
        if floor is None or (max_queries is not None and per_floor.get(floor, 0) >= max_queries):
            continue
        per_floor[floor] = per_floor.get(floor, 0) + 1
        _link(full.image_path(q), dst / q)
    if not per_floor:
        raise ValueError(f"{src}: no query named FLOOR_... for floors {floors} in {full.root / full.query_dir}")
    for f in ROOT_FILES:
        if (src / f).exists():
            _link(src / f, dst / f)
    return dst


def main(outputs: Path, preset: str = "tiny", seed: int = 0, dataset_dir: Path | None = None, floors=None,
         level_only: bool = False, max_queries: int | None = None, num_retrieved: int = 10, resize_max: int = 640,
         virtual_yaws=None, render_max_size: int | None = None, workers: int | None = None) -> dict:
    outputs = Path(outputs)
    outputs.mkdir(parents=True, exist_ok=True)
    seconds, t = {}, time.perf_counter()
    if dataset_dir is None:
        dataset_dir = synthetic.main(outputs / "source-dataset", preset=preset, seed=seed)
        seconds["generate"] = time.perf_counter() - t
    dataset_dir = Path(dataset_dir)
    data = outputs / "dataset"
    if floors or level_only or max_queries is not None:
        subset_dataset(dataset_dir, data, floors, level_only, max_queries)
    elif not data.exists():
        data.symlink_to(dataset_dir.resolve(), target_is_directory=True)
    dataset = InLocDataset(data, cache_dir=outputs)  # the benches read the pose cache from here

    t = time.perf_counter()
    dataset.precompute_poses(num_workers=workers or os.cpu_count() or 1)
    seconds["poses"] = time.perf_counter() - t
    t = time.perf_counter()
    files = pipeline.database_files(dataset, outputs, num_retrieved=num_retrieved, resize_max=resize_max)
    seconds["database_files"] = time.perf_counter() - t

    t = time.perf_counter()
    gmodel = GlobalModel.load(files["global_model"])
    from bench.bench_rendernet import untrained_checkpoint
    ckpt = untrained_checkpoint(outputs / "rendernet-untrained.pt", gmodel, seed)
    virtual_conf = None
    if virtual_yaws:  # fewer virtual views (dry runs): confs/virtual_views.yaml at these yaws only
        virtual_conf = vv.load_conf(None, {"yaws": [float(y) for y in virtual_yaws]})
    refine = {"render_max_size": render_max_size} if render_max_size else None
    pipeline.run_row(dataset, files, outputs, PR_ROW, {"finetune": ckpt}, gt=find_gt(data, None),
                     refine_conf=refine, virtual_conf=virtual_conf)
    seconds["va_pr_row"] = time.perf_counter() - t
    vdir = pipeline.row_dir(outputs, PR_ROW)
    report = json.loads((vdir / "virtual-db-report.json").read_text())
    result = {"outputs": str(outputs), "dataset": str(data), "source_dataset": str(dataset_dir),
              "checkpoint": str(ckpt), "features": str(files["features"]),
              "global_features": str(files["global_features"]), "global_model": str(files["global_model"]),
              "database_views": len(files["db_names"]), "queries": len(files["query_names"]),
              "num_retrieved": num_retrieved, "virtual_dir": str(vdir), "virtual_views": report.get("written"),
              "seconds": seconds, "device": "cuda" if torch.cuda.is_available() else "cpu"}
    (outputs / "prepare.json").write_text(json.dumps(result, indent=1))
    logger.info("device_prepare: %s", json.dumps(result))
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--outputs", type=Path, required=True)
    parser.add_argument("--preset", default="tiny", choices=sorted(synthetic.INLOC_PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dataset", type=Path, help="an existing InLoc-layout dataset instead of generating one")
    parser.add_argument("--floors", nargs="+", help="a subset: these floors only")
    parser.add_argument("--level_only", action="store_true", help="a subset: the cutouts at pitch 0 only")
    parser.add_argument("--max_queries", type=int, help="a subset: at most this many queries per floor")
    parser.add_argument("--num_retrieved", type=int, default=10)
    parser.add_argument("--resize_max", type=int, default=640)
    parser.add_argument("--virtual_yaws", type=float, nargs="+",
                        help="fewer virtual views: these yaws only (default: confs/virtual_views.yaml's)")
    parser.add_argument("--render_max_size", type=int, help="PR's render size (default: the pipeline's)")
    parser.add_argument("--workers", type=int, help="processes recovering the cutout poses (default: CPU count)")
    args = parser.parse_args()
    main(args.outputs, args.preset, args.seed, args.dataset, args.floors, args.level_only, args.max_queries,
         args.num_retrieved, args.resize_max, args.virtual_yaws, args.render_max_size, args.workers)
