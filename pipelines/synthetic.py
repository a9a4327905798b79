"""The embedded demo: generate an InLoc-layout building, run the baseline, print the table.

    python -m pipelines.synthetic [--preset demo|benchmark|tiny] [--seed N] [--outputs DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hloc_rendernet.datasets import synthetic
from pipelines import inloc


def run(preset: str = "demo", seed: int = 0, outputs: Path | None = None, data: Path | None = None,
        **inloc_kwargs) -> dict:
    outputs = Path(outputs or f"outputs/{preset}-{seed}")
    data = Path(data or outputs / "dataset")
    synthetic.main(data, preset=preset, seed=seed)
    return inloc.run(data, outputs, **inloc_kwargs)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="demo", choices=sorted(synthetic.PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, help="where the generated dataset goes (default OUTPUTS/dataset)")
    inloc.add_arguments(parser, outputs_required=False)  # default outputs/{preset}-{seed}
    parser.set_defaults(num_retrieved=None)  # default: the preset's
    args = parser.parse_args()
    num = args.num_retrieved or synthetic.PRESETS[args.preset].get("num_retrieved", inloc.DEFAULTS["num_retrieved"])
    run(args.preset, args.seed, args.outputs, args.data, local=args.local, global_=args.global_,
        matcher=args.matcher, num_retrieved=num)
