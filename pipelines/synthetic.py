"""The embedded demo: generate an InLoc-layout building, run the baseline, print the table.

    python -m pipelines.synthetic [--preset demo|benchmark|tiny] [--seed N] [--outputs DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hloc_rendernet.datasets import synthetic
from pipelines import inloc

# Pipeline settings per preset: resize_max makes the queries' focal length in pixels close to
# the cutouts' (a 4032 px query has f = 3136 px; a 512 px cutout with a 60 degree FOV f = 443 px),
# since XFeat is a single-scale detector.
SETTINGS = {
    "tiny": {"resize_max": 320, "num_retrieved": 10},
    "demo": {"resize_max": 480, "num_retrieved": 20},
    "benchmark": {"resize_max": 640, "num_retrieved": 40},
}


def run(preset: str = "demo", seed: int = 0, outputs: Path | None = None, data: Path | None = None,
        **inloc_kwargs) -> dict:
    """Generate (or reuse) the preset's dataset and run the InLoc pipeline on it."""
    outputs = Path(outputs or f"outputs/{preset}-{seed}")
    data = Path(data or outputs / "dataset")
    synthetic.main(data, preset=preset, seed=seed)
    settings = {**SETTINGS.get(preset, {}), **{k: v for k, v in inloc_kwargs.items() if v is not None}}
    return inloc.run(data, outputs, **settings)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="demo", choices=sorted(synthetic.PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, help="where the generated dataset goes (default OUTPUTS/dataset)")
    inloc.add_arguments(parser, outputs_required=False)  # default outputs/{preset}-{seed}
    parser.set_defaults(num_retrieved=None)  # default: the preset's SETTINGS
    args = parser.parse_args()
    run(args.preset, args.seed, args.outputs, args.data, local=args.local, global_=args.global_,
        matcher=args.matcher, num_retrieved=args.num_retrieved, resize_max=args.resize_max)
