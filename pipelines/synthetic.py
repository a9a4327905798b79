"""The embedded demo: generate an InLoc-layout building, run the baseline and RenderNet, print the table.

    python -m pipelines.synthetic [--preset demo|benchmark|tiny] [--seed N] [--outputs DIR]
        [--baseline_only | --ablation | --rows ROW ...] [--fill_holes R]

By default: the Baseline, Baseline (per-view hypotheses), VA (RenderNet) and VA + PR (full RenderNet) rows
(:data:`pipelines.rendernet.DEMO_ROWS`), after training RenderNet on the
generated ScanNet-layout sequences and fine-tuning it on the generated database (``TRAIN``: the preset's
training size over confs/train_cpu.yaml). ``--ablation``: every row of the paper's Table II
(:data:`pipelines.rendernet.ROWS`), RenderImageNet trained too; ``--baseline_only``: the Baseline row.
Tables go to stdout, ``OUTPUTS/eval.json`` (the evaluation's JSON) and ``OUTPUTS/ablation.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hloc_rendernet.datasets import synthetic
from pipelines import inloc, rendernet

# Pipeline settings per preset: resize_max makes the queries' focal length in pixels close to
# the cutouts' (a 4032 px query has f = 3136 px; a 512 px cutout with a 60 degree FOV f = 443 px),
# since XFeat is a single-scale detector.
SETTINGS = {
    "tiny": {"resize_max": 320, "num_retrieved": 10},
    "demo": {"resize_max": 480, "num_retrieved": 20},
    "benchmark": {"resize_max": 640, "num_retrieved": 40},
    "inloc": {"resize_max": 640, "num_retrieved": 40},
}
# Training size per preset, over confs/train_cpu.yaml (pretraining on DATA/scannet, fine-tuning on the
# database cutouts); the CPU minutes are what a 2-core machine takes.
TRAIN = {
    "tiny": {"data": {"image_size": [160, 120], "val_split": "frames", "frame_window": 4},
             "train": {"epochs": 1, "pairs_per_epoch": 4, "batch_size": 2, "val_pairs": 2, "progress": False},
             "finetune": {"epochs": 1, "pairs_per_epoch": 4, "val_frame_every": 4}},
    "demo": {},
    "benchmark": {"train": {"epochs": 3, "pairs_per_epoch": 400, "batch_size": 4, "val_pairs": 24},
                  "finetune": {"epochs": 2, "pairs_per_epoch": 400},
                  "cache": {"max_frames": 700}},  # all 576 cutouts (~1.5 MB each): no re-reading of XYZcut
    "inloc": {"train": {"epochs": 3, "pairs_per_epoch": 400, "batch_size": 4, "val_pairs": 24},
              "finetune": {"epochs": 2, "pairs_per_epoch": 400},
              "cache": {"max_frames": 2700}},  # all 2,592 cutouts (~4 GB): no re-reading of XYZcut
}


def train_overrides(preset: str, fill_holes: int = 0) -> dict:
    """The preset's training overrides (``TRAIN``), with I_p's holes filled within ``fill_holes`` px (the render
    conf's ``fill_holes``; the checkpoint carries it to the virtual database and PR) where it is not 0."""
    if int(fill_holes) < 0:
        raise ValueError(f"fill_holes must be 0 (off) or a radius in pixels, not {fill_holes}")
    overrides = dict(TRAIN.get(preset) or {})
    if fill_holes:
        overrides["render"] = {**overrides.get("render", {}), "fill_holes": int(fill_holes)}
    return overrides


def run(preset: str = "demo", seed: int = 0, outputs: Path | None = None, data: Path | None = None,
        rows=rendernet.DEMO_ROWS, overwrite: bool = False, fill_holes: int = 0, **inloc_kwargs) -> dict:
    """Generate (or reuse) the preset's dataset and run the rows of the ablation on it (the InLoc pipeline,
    then VA / PR); returns {row: evaluation}. fill_holes: :func:`train_overrides`."""
    outputs = Path(outputs or f"outputs/{preset}-{seed}")
    data = Path(data or outputs / "dataset")
    synthetic.main(data, preset=preset, seed=seed)
    settings = {**SETTINGS.get(preset, {}), **{k: v for k, v in inloc_kwargs.items() if v is not None}}
    if tuple(rows) == ("Baseline",):
        return {"Baseline": inloc.run(data, outputs, overwrite=overwrite, **settings).evaluation}
    return rendernet.run(data, outputs, rows=rows, train_overrides=train_overrides(preset, fill_holes),
                         overwrite=overwrite, **settings)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="demo", choices=sorted(synthetic.INLOC_PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, help="where the generated dataset goes (default OUTPUTS/dataset)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--ablation", action="store_true", help="every row of the paper's Table II")
    which.add_argument("--baseline_only", action="store_true", help="the Baseline row only")
    which.add_argument("--rows", nargs="+", choices=list(rendernet.ROWS),
                       help="these rows only (e.g. to redo the rows a new network changes; eval.json keeps the others)")
    parser.add_argument("--fill_holes", type=int, default=0,
                        help="fill I_p's holes within this many px (render conf fill_holes; 0, the default: off)")
    inloc.add_arguments(parser, outputs_required=False)  # default outputs/{preset}-{seed}
    parser.set_defaults(num_retrieved=None)  # default: the preset's SETTINGS
    args = parser.parse_args()
    rows = tuple(args.rows) if args.rows else tuple(rendernet.ROWS) if args.ablation else \
        ("Baseline",) if args.baseline_only else rendernet.DEMO_ROWS
    run(args.preset, args.seed, args.outputs, args.data, rows, local=args.local, global_=args.global_,
        matcher=args.matcher, num_retrieved=args.num_retrieved, resize_max=args.resize_max, backend=args.backend,
        thresholds=args.thresholds, strict=args.strict, overwrite=args.overwrite, fill_holes=args.fill_holes)
