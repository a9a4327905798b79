"""Evaluation of a results file against ground truth, the InLoc way.

Accuracy = percentage of ground-truth queries whose estimated pose is within each
(position, rotation) threshold, per floor (``DUC1``/``DUC2``... read from the query name)
and overall. Queries missing from the results count as failures; results of queries the
ground truth lacks are counted, printed and not scored (an error with ``strict``).

Thresholds (``--thresholds``): ``inloc`` (default), InLoc's leaderboard's (0.25 m, 10°) / (0.5 m, 10°) /
(1 m, 10°), at which the numbers the RenderNet paper quotes for other methods were scored; ``paper``, the
ones printed in the paper's tables, (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°), which are Aachen's.

    python -m hloc_rendernet.evaluate --results R --gt G [--name ROW] [--json OUT/eval.json]
        [--thresholds inloc|paper] [--strict]

The JSON file: ``{"thresholds": {"name", "values": [[m, deg], ...]}, "ROW": {"DUC1": [a1, a2, a3], ...,
"all": [...], "details": {...}}, ...}``; rows are added or replaced, never scored at two threshold sets.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

from . import logger, provenance
from .geometry import pose_error
from .io import FormatError, read_poses

THRESHOLD_SETS = {  # (m, deg) per threshold
    "inloc": ((0.25, 10.0), (0.5, 10.0), (1.0, 10.0)),  # InLoc's leaderboard (visuallocalization.net)
    "paper": ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0)),  # printed in the RenderNet paper: Aachen's
}
THRESHOLD_LABELS = {"inloc": "InLoc's thresholds", "paper": "the paper's (Aachen's) thresholds",
                    "custom": "custom thresholds"}
DEFAULT_THRESHOLDS = "inloc"
THRESHOLDS = THRESHOLD_SETS[DEFAULT_THRESHOLDS]
# eval.json files written before the record existed hold rows scored at the then only set, the paper's
LEGACY_THRESHOLDS = "paper"
THRESHOLDS_KEY = "thresholds"
FLOOR_PATTERN = r"(DUC\d+)"


def resolve_thresholds(thresholds=DEFAULT_THRESHOLDS) -> tuple[str, tuple[tuple[float, float], ...]]:
    """(name, ((m, deg), ...)) of a set's name (:data:`THRESHOLD_SETS`) or of explicit (m, deg) pairs (named
    after the set they equal, else "custom")."""
    if isinstance(thresholds, str):
        if thresholds not in THRESHOLD_SETS:
            raise ValueError(f"unknown thresholds {thresholds!r} (known: {', '.join(THRESHOLD_SETS)})")
        return thresholds, THRESHOLD_SETS[thresholds]
    try:
        values = tuple((float(t), float(r)) for t, r in thresholds)
    except (TypeError, ValueError) as e:
        raise ValueError(f"thresholds must be a name ({', '.join(THRESHOLD_SETS)}) or (m, deg) pairs, "
                         f"got {thresholds!r}") from e
    name = next((n for n, v in THRESHOLD_SETS.items() if v == values), "custom")
    return name, values


def thresholds_text(thresholds=DEFAULT_THRESHOLDS) -> str:
    """E.g. "InLoc's thresholds (0.25 m, 10°) / (0.5 m, 10°) / (1 m, 10°)"."""
    name, values = resolve_thresholds(thresholds)
    return f"{THRESHOLD_LABELS[name]} " + " / ".join(f"({t:g} m, {r:g}°)" for t, r in values)


def thresholds_record(thresholds=DEFAULT_THRESHOLDS) -> dict:
    """The eval.json entry saying which thresholds scored its rows."""
    name, values = resolve_thresholds(thresholds)
    return {"name": name, "values": [[t, r] for t, r in values]}


def floor_of(name: str, pattern: str = FLOOR_PATTERN) -> str | None:
    match = re.search(pattern, name)
    return match.group(1) if match else None


def _by_basename(poses: dict[str, np.ndarray], what: str) -> dict[str, np.ndarray]:
    """{basename: pose}: InLoc's results name queries by file name; two names of one file contradict."""
    out, full = {}, {}
    for name, T in poses.items():
        key = name.split("/")[-1]
        if key in out:
            raise ValueError(f"{what}: {full[key]} and {name} are the same query twice (queries are matched by "
                             "file name)")
        out[key], full[key] = T, name
    return out


def coverage(results: dict[str, np.ndarray], gt: dict[str, np.ndarray], results_what: str = "results",
             gt_what: str = "ground truth") -> dict[str, list[str]]:
    """Query basenames: ``missing`` (in the ground truth, not in the results: failures) and ``unscored`` (in the
    results, not in the ground truth), both sorted; *_what: the inputs' names in errors."""
    res, truth = set(_by_basename(results, results_what)), set(_by_basename(gt, gt_what))
    return {"missing": sorted(truth - res), "unscored": sorted(res - truth)}


def evaluate(results: dict[str, np.ndarray], gt: dict[str, np.ndarray], thresholds=DEFAULT_THRESHOLDS,
             floor_pattern: str = FLOOR_PATTERN) -> dict:
    """Accuracy per floor and overall.

    results, gt: {query name or basename: cam_from_world 4 x 4}; thresholds: a name of
    :data:`THRESHOLD_SETS` or (m, deg) pairs.
    Returns {floor or "all": {"recall": [% per threshold], "median_position_m", "median_rotation_deg",
    "failures", "num_queries"}}.
    """
    _, thresholds = resolve_thresholds(thresholds)
    results = _by_basename(results, "results")
    groups: dict[str, list] = {"all": []}
    for key, T_gt in sorted(_by_basename(gt, "ground truth").items()):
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


def markdown_table(rows: dict[str, dict], thresholds=DEFAULT_THRESHOLDS) -> str:
    """rows: {row name: evaluate() output} -> markdown table, one column per floor; the header names the
    thresholds (their set and values)."""
    name, values = resolve_thresholds(thresholds)
    groups = ordered_groups(rows.values())
    thr = " / ".join(f"{t:g} m, {r:g}°" for t, r in values)
    lines = [f"| Method ({THRESHOLD_LABELS[name]}) | " + " | ".join(f"{g} ({thr})" for g in groups) + " |",
             "|---|" + "---|" * len(groups)]
    for row, res in rows.items():
        cells = [" / ".join(f"{x:.1f}" for x in res[g]["recall"]) if g in res else "-" for g in groups]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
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


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check_json(data, path: Path) -> tuple[dict | None, dict[str, dict]]:
    """(thresholds record or None, {row: row}) of an evaluation JSON's content; FormatError naming the file
    and what is wrong where it is not :func:`write_json`'s shape."""
    expected = '{"thresholds": {"name", "values"}, "ROW": {"DUC1": [a1, a2, a3], ..., "all": [...]}}'
    if not isinstance(data, dict):
        raise FormatError(f"{path}: an evaluation file holds a JSON object {expected}, not a {type(data).__name__}")
    record = data.get(THRESHOLDS_KEY)
    if record is not None:
        values = record.get("values") if isinstance(record, dict) else None
        if not (isinstance(record, dict) and isinstance(record.get("name"), str) and isinstance(values, list)
                and values and all(isinstance(v, list) and len(v) == 2 and all(map(_is_number, v))
                                   for v in values)):
            raise FormatError(f"{path}: its {THRESHOLDS_KEY!r} entry must be {{\"name\": str, \"values\": "
                              f"[[m, deg], ...]}}, got {record!r}")
    num = len(record["values"]) if record is not None else len(THRESHOLD_SETS[LEGACY_THRESHOLDS])
    rows = {k: v for k, v in data.items() if k != THRESHOLDS_KEY}
    for name, row in rows.items():
        if not isinstance(row, dict) or "all" not in row:
            raise FormatError(f"{path}: row {name!r} must be an object {{\"DUC1\": [...], ..., \"all\": [...]}}, "
                              f"got {json.dumps(row)[:80]}")
        for group, recall in row.items():
            if group == "details":
                if not isinstance(recall, dict):
                    raise FormatError(f"{path}: row {name!r}: 'details' must be an object, got {recall!r}")
            elif not (isinstance(recall, list) and len(recall) == num and all(map(_is_number, recall))):
                raise FormatError(f"{path}: row {name!r}, {group!r}: expected {num} accuracies (one per "
                                  f"threshold), got {json.dumps(recall)[:80]}")
    return record, rows


def read_json(path: Path) -> tuple[dict, dict[str, dict]]:
    """(thresholds record, {row: {"DUC1": [...], ..., "all": [...], "details": {...}}}) of an evaluation JSON;
    a file without a record (written before it existed) was scored at :data:`LEGACY_THRESHOLDS`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"evaluation file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise FormatError(f"evaluation file {path} is not valid JSON ({e})") from e
    record, rows = check_json(data, path)
    return record or thresholds_record(LEGACY_THRESHOLDS), rows


def record(gt: Path | None, thresholds=DEFAULT_THRESHOLDS, floor_pattern: str = FLOOR_PATTERN) -> dict:
    """The provenance record of an evaluation JSON (a sidecar): the ground truth's identity, the thresholds and
    the floor pattern, not the rows (rows of several runs are merged into one file)."""
    return provenance.make_record("evaluate", {"thresholds": thresholds_record(thresholds),
                                               "floor_pattern": floor_pattern},
                                  {"gt": provenance.file_identity(gt)})


def write_json(path: Path, name: str, res: dict, thresholds=DEFAULT_THRESHOLDS, gt: Path | None = None,
               overwrite: bool = False) -> Path:
    """Add or replace row ``name`` in an evaluation JSON file (other rows are kept), with its thresholds record.

    Only into a file of ours with the same record (:func:`record`: the same ground truth and thresholds): another
    record is refused unless overwrite (which starts a new file), a file without our record always; a file of
    ours of another shape is refused and left as is. Rows scored at other thresholds are never mixed."""
    path = Path(path)
    if name == THRESHOLDS_KEY:
        raise ValueError(f"{THRESHOLDS_KEY!r} cannot be a row name: the evaluation file's record of its "
                         "thresholds has that key")
    trec, rec = thresholds_record(thresholds), record(gt, thresholds)
    rows = {}
    if path.exists():
        provenance.check_owned(path, "evaluate", "evaluation file")  # a file not ours is never read into ours
        try:
            old, rows = read_json(path)
        except FormatError as e:
            raise FormatError(f"{e}; not overwriting it") from None
        if rows and (old["name"], old["values"]) != (trec["name"], trec["values"]):
            raise ValueError(f"{path} holds rows scored at {thresholds_text(old['values'])}, this row at "
                             f"{thresholds_text(trec['values'])}: one file never mixes the two. Evaluate "
                             f"with thresholds {old['name']!r} (--thresholds {old['name']}), or write to "
                             "another file (--json) or outputs folder")
    # recompute=False: under overwrite the rows of other runs against the same ground truth are kept
    if provenance.prepare(path, rec, overwrite, "evaluation file", recompute=False) == "new":
        rows = {}  # absent, or ours of another ground truth replaced under overwrite
    rows[name] = to_json_row(res)
    provenance.write_text(path, json.dumps({THRESHOLDS_KEY: trec, **rows}, indent=2), rec)
    return path


def main(results: Path, gt: Path, name: str = "Baseline", json_path: Path | None = None,
         thresholds=DEFAULT_THRESHOLDS, strict: bool = False, overwrite: bool = False) -> dict:
    """Evaluate, print the markdown table and the queries' coverage, optionally write the JSON row.

    Ground-truth queries without a result count as failures; results of queries the ground truth lacks are
    not scored: a warning, a ValueError with ``strict``. overwrite: see :func:`write_json`.
    """
    gt_poses = read_poses(gt)
    if not gt_poses:
        raise ValueError(f"ground-truth file {gt} has no poses")
    poses = read_poses(results)
    cover = coverage(poses, gt_poses, str(results), str(gt))
    unscored, missing = cover["unscored"], cover["missing"]
    if unscored:
        msg = (f"the ground truth {gt} lacks {len(unscored)} of the {len(poses)} queries of {results} "
               f"({', '.join(unscored[:5])}{', ...' if len(unscored) > 5 else ''}): they are not scored")
        if strict:
            raise ValueError(msg + " (strict)")
        logger.warning("%s.", msg[0].upper() + msg[1:])
    res = evaluate(poses, gt_poses, thresholds)
    print(markdown_table({name: res}, thresholds))
    print()
    print(details_table({name: res}))
    print()
    print(f"Queries: {len(gt_poses)} in the ground truth, {len(poses)} in the results; {len(missing)} without a "
          f"result (failures), {len(unscored)} not in the ground truth (not scored).")
    if json_path is not None:
        write_json(json_path, name, res, thresholds, gt, overwrite)
        logger.info("Wrote row %r to %s.", name, json_path)
    return res


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--gt", type=Path, required=True)
    parser.add_argument("--name", default="Baseline", help="row name in the table and JSON")
    parser.add_argument("--json", type=Path, help="write/update this evaluation JSON file")
    parser.add_argument("--thresholds", choices=sorted(THRESHOLD_SETS), default=DEFAULT_THRESHOLDS,
                        help="inloc: (0.25 m, 10°) / (0.5 m, 10°) / (1 m, 10°) (default); paper: the paper's "
                             "printed (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°), Aachen's")
    parser.add_argument("--strict", action="store_true",
                        help="results of queries the ground truth lacks are an error (default: a warning)")
    parser.add_argument("--overwrite", action="store_true", help="replace an evaluation file of ours of another gt")
    args = parser.parse_args()
    main(args.results, args.gt, args.name, args.json, args.thresholds, args.strict, args.overwrite)
