"""Evaluation of a results file against ground truth, the InLoc way.

Accuracy = percentage of ground-truth queries whose estimated pose is within each
(position, rotation) threshold, per floor (``DUC1``/``DUC2``... read from the query name)
and overall. Queries missing from the results count as failures.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

from . import logger, provenance
from .geometry import pose_error
from .io import read_poses

THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))  # (m, deg), the paper's and InLoc's
FLOOR_PATTERN = r"(DUC\d+)"


def floor_of(name: str, pattern: str = FLOOR_PATTERN) -> str | None:
    match = re.search(pattern, name)
    return match.group(1) if match else None


def evaluate(results: dict[str, np.ndarray], gt: dict[str, np.ndarray], thresholds=THRESHOLDS,
             floor_pattern: str = FLOOR_PATTERN) -> dict:
    """Accuracy per floor and overall.

    results, gt: {query basename: cam_from_world 4 x 4}.
    Returns {floor or "all": {"recall": [% per threshold], "median_position_m", "median_rotation_deg",
    "failures", "num_queries"}}.
    """
    results = {name.split("/")[-1]: T for name, T in results.items()}
    groups: dict[str, list] = {"all": []}
    for name, T_gt in sorted(gt.items()):
        key = name.split("/")[-1]
        err = pose_error(results[key], T_gt) if key in results else (np.inf, np.inf)
        groups["all"].append(err)
        floor = floor_of(key, floor_pattern)
        if floor is not None:
            groups.setdefault(floor, []).append(err)
    out = {}
    for group, errors in sorted(groups.items(), key=lambda kv: (kv[0] == "all", kv[0])):
        errors = np.array(errors, dtype=np.float64).reshape(-1, 2)
        recall = [float(100.0 * np.mean((errors[:, 0] < t) & (errors[:, 1] < r))) if len(errors) else 0.0
                  for t, r in thresholds]
        out[group] = {
            "recall": recall,
            "median_position_m": float(np.median(errors[:, 0])) if len(errors) else float("nan"),
            "median_rotation_deg": float(np.median(errors[:, 1])) if len(errors) else float("nan"),
            "failures": int(np.isinf(errors[:, 0]).sum()),
            "num_queries": int(len(errors)),
        }
    return out


def ordered_groups(evaluations) -> list[str]:
    """The groups of some evaluate() outputs: the floors sorted, then "all" (the tables' column order)."""
    return sorted({g for e in evaluations for g in e}, key=lambda g: (g == "all", g))


def markdown_table(rows: dict[str, dict], thresholds=THRESHOLDS) -> str:
    """rows: {row name: evaluate() output} -> markdown table, one column per floor."""
    groups = ordered_groups(rows.values())
    thr = " / ".join(f"{t:g} m, {r:g}°" for t, r in thresholds)
    lines = ["| Method | " + " | ".join(f"{g} ({thr})" for g in groups) + " |",
             "|---|" + "---|" * len(groups)]
    for name, res in rows.items():
        cells = [" / ".join(f"{x:.1f}" for x in res[g]["recall"]) if g in res else "-" for g in groups]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def details_table(rows: dict[str, dict]) -> str:
    """Median errors and failures per row and floor."""
    lines = ["| Method | Floor | queries | failures | median position (m) | median rotation (°) |",
             "|---|---|---|---|---|---|"]
    for name, res in rows.items():
        for g, r in res.items():
            lines.append(f"| {name} | {g} | {r['num_queries']} | {r['failures']} | "
                         f"{r['median_position_m']:.3f} | {r['median_rotation_deg']:.2f} |")
    return "\n".join(lines)


def to_json_row(res: dict) -> dict:
    """The evaluation JSON shape: {"DUC1": [a1, a2, a3], ..., "all": [...], "details": {...}}."""
    row = {g: r["recall"] for g, r in res.items()}
    row["details"] = res
    return row


def record(gt: Path | None, thresholds=THRESHOLDS, floor_pattern: str = FLOOR_PATTERN) -> dict:
    """The provenance record of an evaluation JSON (a sidecar): the ground truth's identity and the conf, not the
    rows (rows of several runs are merged into one file)."""
    return provenance.make_record("evaluate", {"thresholds": thresholds, "floor_pattern": floor_pattern},
                                  {"gt": provenance.file_identity(gt)})


def write_json(path: Path, name: str, res: dict, gt: Path | None = None, overwrite: bool = False) -> Path:
    """Add or replace row ``name`` in an evaluation JSON file (other rows are kept): only into a file of ours with
    the same record (:func:`record`: the same ground truth); another record is refused unless overwrite (which
    starts a new file), a file without our record always."""
    path = Path(path)
    data = {}
    rec = record(gt)
    if provenance.prepare(path, rec, overwrite, "evaluation file") == "reuse":
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"existing evaluation file {path} is not valid JSON ({e}); not overwriting it") from e
    data[name] = to_json_row(res)
    provenance.write_text(path, json.dumps(data, indent=2), rec)
    return path


def main(results: Path, gt: Path, name: str = "Baseline", json_path: Path | None = None,
         overwrite: bool = False) -> dict:
    """Evaluate, print the markdown table, optionally write the JSON row."""
    gt_poses = read_poses(gt)
    if not gt_poses:
        raise ValueError(f"ground-truth file {gt} has no poses")
    res = evaluate(read_poses(results), gt_poses)
    print(markdown_table({name: res}))
    print()
    print(details_table({name: res}))
    if json_path is not None:
        write_json(json_path, name, res, gt, overwrite)
        logger.info("Wrote row %r to %s.", name, json_path)
    return res


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--gt", type=Path, required=True)
    parser.add_argument("--name", default="Baseline", help="row name in the table and JSON")
    parser.add_argument("--json", type=Path, help="write/update this evaluation JSON file")
    parser.add_argument("--overwrite", action="store_true", help="replace an evaluation file of ours of another gt")
    args = parser.parse_args()
    main(args.results, args.gt, args.name, args.json, args.overwrite)
