"""Where view augmentation helps or fails: retrieval recall real-only against real + virtual, the PnP inliers
that come from virtual views, and each VA row against the same-PnP control, per floor.

On a finished ablation folder of :mod:`pipelines.synthetic` / :mod:`pipelines.rendernet` over a *generated*
dataset (the ground truth of what a view sees exists only there), for every row whose results logs are in OUT:

- **Retrieval recall@k** (k = 1, 5, 10, 20, 40) of each row's retrieval (the pairs file named by its logs):
  the share of queries with a *right* view among their top k, a right view seeing at least ``--min_overlap`` of
  the query's pixels. Real and virtual views are measured the same way (:func:`synthetic.view_overlap`: the
  query's ground-truth points seen from the view's pose, by ray casting the floor rebuilt from the dataset's
  marker), so that real-only and real + virtual retrieval compare; its agreement with the generator's
  ``query_overlaps.txt`` on the real views is printed as a check. Also per row: the share of the top k that is
  virtual, and of queries whose first right view is a virtual one.
- **Virtual inlier share**: the PnP inliers (the coarse pose's, before PR) from virtual views over all inliers,
  summed over the successful queries, and the share of queries with at least one virtual inlier.
- **VA minus control**: each VA row's recall minus ``--control``'s (default ``Baseline (per-view hypotheses)``,
  the Baseline with the VA rows' PnP) at every threshold of OUT/eval.json, in points and in queries.

    python -m bench.bench_va --outputs OUT [--data OUT/dataset] [--rows ROW ...] [--min_overlap 0.2] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hloc_rendernet import evaluate, logger, provenance
from hloc_rendernet.datasets import synthetic
from hloc_rendernet.datasets.inloc import parse_cutout_name
from hloc_rendernet.io import VIRTUAL_PREFIX, FormatError, open_h5, parse_retrieval, require_file
from hloc_rendernet.pairs_from_overlaps import read_overlaps
from pipelines.rendernet import ROWS, row_slug

KS = (1, 5, 10, 20, 40)
CONTROL = "Baseline (per-view hypotheses)"


def row_logs(outputs: Path, row: str) -> Path | None:
    """The results logs of a row in OUT (None when the row was not run there with our localize)."""
    found = sorted(Path(outputs).glob(f"InLoc_*_{row_slug(row)}.txt_logs.json"))
    return found[0] if found else None


class Overlaps:
    """Share of each query's pixels a real or virtual view sees, from the generated floors (cached per pair)."""

    def __init__(self, dataset_dir: Path, virtual_geometry: list[Path]):
        self.dataset_dir = Path(dataset_dir)
        self.knobs, self.seed = synthetic.dataset_knobs(self.dataset_dir)
        self.scenes, self.points, self.views, self.cache = {}, {}, {}, {}
        self.geometry = [Path(p) for p in virtual_geometry]
        self.cutout_camera = synthetic.cutout_camera(self.knobs)

    def scene(self, floor: str):
        if floor not in self.scenes:
            self.scenes[floor] = synthetic.build_floor(self.knobs, self.seed, floor)
        return self.scenes[floor]

    def query(self, name: str):
        """(points (P, 3), pixel count) of a query named like the generator's (FLOOR_IMG_0001.JPG)."""
        if name not in self.points:
            base = Path(name).name
            floor, index = base.split("_IMG_")[0], int(Path(base).stem.split("_IMG_")[1]) - 1
            self.points[name] = synthetic.query_points(self.scene(floor), index)
        return self.points[name]

    def view(self, name: str) -> tuple[str, dict, np.ndarray]:
        """(floor, camera, cam_from_world) of a retrieved view: a cutout's true pose, a virtual view's recorded one
        (read once: a view is retrieved by many queries)."""
        if name not in self.views:
            self.views[name] = self._cutout(name) if not name.startswith(VIRTUAL_PREFIX) else self._virtual(name)
        return self.views[name]

    def _cutout(self, name: str):
        c = parse_cutout_name(name)
        world_from_scan = dict(self.scene(c.floor).scans)[c.scan]
        return c.floor, self.cutout_camera, synthetic.cutout_pose(world_from_scan, c.yaw, c.pitch)

    def _virtual(self, name: str):
        for path in self.geometry:
            with open_h5(path, what="virtual geometry file") as fd:
                if name in fd:
                    g = fd[name]
                    camera = {"model": g["camera"].attrs["model"], "width": int(g["camera"].attrs["width"]),
                              "height": int(g["camera"].attrs["height"]), "params": g["camera"][()].tolist()}
                    return str(g.attrs["floor"]), camera, g["cam_from_world"][()]
        raise KeyError(f"virtual view {name!r} is in no virtual geometry file of {[str(p) for p in self.geometry]}")

    def __call__(self, query: str, view: str) -> float:
        key = (query, view)
        if key not in self.cache:
            floor, camera, T = self.view(view)
            points, n_total = self.query(query)
            self.cache[key] = 0.0 if floor != evaluate.floor_of(query) else synthetic.view_overlap(
                self.scene(floor), points, n_total, camera, T, self.knobs["overlap_depth_tol"])
        return self.cache[key]


def recall_table(retrieval: dict[str, list[str]], right, queries: list[str], ks=KS) -> dict:
    """{group: {"recall": [% per k], "virtual_share": [% of the top k], "first_right_virtual": %}} per floor."""
    groups = defaultdict(list)  # {floor or "all": [query]}
    for q in queries:
        groups[evaluate.floor_of(q) or "other"].append(q)
        groups["all"].append(q)
    out = {}
    for g, qs in sorted(groups.items(), key=lambda kv: (kv[0] == "all", kv[0])):
        lists = [retrieval.get(q, []) for q in qs]
        firsts = [next((i for i, v in enumerate(vs) if right(q, v)), None) for q, vs in zip(qs, lists)]
        out[g] = {"recall": [100.0 * sum(f is not None and f < k for f in firsts) / len(qs) for k in ks],
                  "virtual_share": [100.0 * np.mean([np.mean([v.startswith(VIRTUAL_PREFIX) for v in vs[:k]])
                                                     if vs else 0.0 for vs in lists]) for k in ks],
                  "first_right_virtual": 100.0 * sum(f is not None and vs[f].startswith(VIRTUAL_PREFIX)
                                                     for f, vs in zip(firsts, lists)) / len(qs)}
    return out


def inlier_share(logs: dict, queries: list[str]) -> dict:
    """{group: {"virtual_inliers": % of the coarse PnP inliers, "queries_with_virtual": %}} per floor."""
    acc = defaultdict(lambda: [0, 0, 0, 0])  # virtual inliers, inliers, queries with a virtual inlier, queries
    for q in queries:
        log = logs["loc"].get(q)
        if log is None:
            continue
        inliers = log.get("coarse", log).get("num_inliers", 0) if log.get("success") else 0
        virtual = log.get("num_virtual_inliers", 0) if log.get("success") else 0
        for g in (evaluate.floor_of(q) or "other", "all"):
            a = acc[g]
            a[0] += virtual
            a[1] += inliers
            a[2] += virtual > 0
            a[3] += 1
    return {g: {"virtual_inliers": 100.0 * a[0] / max(a[1], 1), "queries_with_virtual": 100.0 * a[2] / max(a[3], 1)}
            for g, a in sorted(acc.items(), key=lambda kv: (kv[0] == "all", kv[0]))}


def main(outputs: Path, dataset_dir: Path | None = None, rows=None, min_overlap: float = 0.2,
         control: str = CONTROL, json_path: Path | None = None, overwrite: bool = False) -> dict:
    outputs = Path(outputs)
    dataset_dir = Path(dataset_dir or outputs / "dataset")
    eval_path = require_file(outputs / "eval.json", "evaluation file (run the pipeline first)")
    thresholds, evaluations = evaluate.read_json(eval_path)
    rows = list(rows or [r for r in ROWS if r in evaluations and row_logs(outputs, r) is not None])
    logs = {}
    for row in rows:
        path = row_logs(outputs, row)
        if path is None:
            raise FileNotFoundError(f"no results logs of row {row!r} in {outputs} (InLoc_*_{row_slug(row)}"
                                    ".txt_logs.json): run it with this package's localize (--backend own)")
        try:
            logs[row] = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise FormatError(f"results logs {path} are not valid JSON ({e})") from e
    if not logs:
        raise ValueError(f"no row of {eval_path} has results logs in {outputs}")
    geometry = sorted({Path(lg["virtual_geometry"]) for lg in logs.values() if lg.get("virtual_geometry")})
    overlaps = Overlaps(dataset_dir, geometry)
    queries = sorted({q for lg in logs.values() for q in lg["loc"]})
    retrievals = {}  # one recall table per pairs file (rows that share their retrieval share it)
    for row, lg in logs.items():
        retrievals.setdefault(str(lg["retrieval"]), []).append(row)
    views = {p: parse_retrieval(require_file(Path(p), "retrieval pairs file named by the logs")) for p in retrievals}
    todo = sorted({(q, v) for r in views.values() for q in queries for v in r.get(q, [])})
    for q, v in tqdm(todo, desc="overlaps", mininterval=5):
        overlaps(q, v)
    right = lambda q, v: overlaps(q, v) >= min_overlap  # noqa: E731
    recall = {" / ".join(rs): recall_table(views[p], right, queries) for p, rs in retrievals.items()}

    # the check: the ray-cast overlaps of the real views against the generator's query_overlaps.txt
    truth = defaultdict(float, {(q, r): v for q, views in read_overlaps(dataset_dir / "query_overlaps.txt").items()
                                for r, v in views})
    real = [(q, v) for q, v in overlaps.cache if not v.startswith(VIRTUAL_PREFIX)]
    agree = np.mean([(truth[k] >= min_overlap) == right(*k) for k in real]) if real else float("nan")
    diff = np.median([abs(truth[k] - overlaps.cache[k]) for k in real]) if real else float("nan")

    inliers = {row: inlier_share(lg, queries) for row, lg in logs.items() if lg.get("virtual_geometry")}
    deltas = {}
    if control in evaluations:
        for row in inliers:
            if row in evaluations:
                deltas[row] = {g: [a - b for a, b in zip(evaluations[row][g], evaluations[control][g])]
                               for g in evaluations[control] if g in evaluations[row] and g != "details"}
    report = {"min_overlap": min_overlap, "thresholds": thresholds, "queries": len(queries),
              "real_view_agreement": float(agree), "real_view_median_abs_difference": float(diff),
              "recall": recall, "inliers": inliers, "control": control, "minus_control": deltas}
    print_report(report, thresholds["values"])
    if json_path is not None:
        rec = provenance.guard(Path(json_path), "bench_va", {"eval": provenance.file_identity(eval_path)},
                               conf={"min_overlap": min_overlap, "control": control, "rows": rows},
                               overwrite=overwrite, what="bench report")
        provenance.write_text(Path(json_path), json.dumps(report, indent=1) + "\n", rec)
    return report


def _fmt(xs) -> str:
    return " / ".join(f"{x:.0f}" for x in xs)


def print_report(report: dict, thresholds) -> None:
    print(f"\nRetrieval recall (%) at k = {', '.join(map(str, KS))}; right view: sees >= {report['min_overlap']:g} "
          f"of the query ({report['queries']} queries). Ray-cast overlaps agree with query_overlaps.txt on "
          f"{100 * report['real_view_agreement']:.1f}% of the real views retrieved (median |difference| "
          f"{report['real_view_median_abs_difference']:.3f}).")
    groups = list(next(iter(report["recall"].values())))
    print("| retrieval of | " + " | ".join(groups) + " | virtual share of top k (all) | first right view virtual |")
    print("|---|" + "---|" * (len(groups) + 2))
    for rows, t in report["recall"].items():
        print(f"| {rows} | " + " | ".join(_fmt(t[g]["recall"]) for g in groups)
              + f" | {_fmt(t['all']['virtual_share'])} | {t['all']['first_right_virtual']:.0f}% |")
    if report["inliers"]:
        print("\nPnP inliers from virtual views (% of the coarse pose's inliers; % of queries with any)")
        print("| row | " + " | ".join(groups) + " |")
        print("|---|" + "---|" * len(groups))
        for row, t in report["inliers"].items():
            print(f"| {row} | " + " | ".join(f"{t[g]['virtual_inliers']:.1f} ({t[g]['queries_with_virtual']:.0f}%)"
                                             if g in t else "-" for g in groups) + " |")
    if report["minus_control"]:
        th = ", ".join(f"({m:g} m, {d:g}°)" for m, d in thresholds)
        print(f"\nVA rows minus {report['control']} (points at {th})")
        print("| row | " + " | ".join(groups) + " |")
        print("|---|" + "---|" * len(groups))
        for row, t in report["minus_control"].items():
            print(f"| {row} | " + " | ".join(" / ".join(f"{x:+.1f}" for x in t[g]) if g in t else "-"
                                             for g in groups) + " |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--outputs", type=Path, required=True, help="an ablation folder over a generated dataset")
    parser.add_argument("--data", type=Path, help="the generated dataset (default OUTPUTS/dataset)")
    parser.add_argument("--rows", nargs="+", choices=list(ROWS), help="default: every row with logs in OUTPUTS")
    parser.add_argument("--min_overlap", type=float, default=0.2)
    parser.add_argument("--control", default=CONTROL, choices=list(ROWS))
    parser.add_argument("--json", type=Path, help="also write the report here")
    parser.add_argument("--overwrite", action="store_true", help="replace a report of ours made from other inputs")
    args = parser.parse_args()
    logger.info("bench_va on %s", args.outputs)
    main(args.outputs, args.data, args.rows, args.min_overlap, args.control, args.json, args.overwrite)
