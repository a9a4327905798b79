"""Time per query of Baseline, VA and VA + PR, in one process and interleaved, with the share of each step.

On an ablation output folder of :mod:`pipelines.rendernet` (the baseline's files in OUT and the VA rows' folder
``OUT/virtual/rendernet-finetune``), each query of a seeded subset goes through every configuration in turn, the
order rotating from query to query so that no configuration always meets the caches cold (or warm):

- Baseline: the query's local features (its image read, resized by the folder's ``resize_max`` and described,
  as extract_features does); retrieval (what pairs_from_retrieval does for one query: its stored global
  descriptor against the database's, top-k); matching of its k pairs (match_features' model on the stored
  features); 2D-3D + PnP (:func:`localize.localize_query`, localize_inloc's pooled RANSAC);
- VA: the same against the real + virtual views (the PCA whitening learned once on all their descriptors, as
  the pipeline does), localized with the virtual geometry and the VA rows' PnP (the conf of its logs: the
  per-view hypotheses);
- VA + PR: VA, then :meth:`PoseRefiner.refine`, its pieces timed apart: the source views (read or LRU-cached),
  the render, RenderNet_L (the rest of ``describe``), the matching and the PnP.

Database-side work (loading and whitening the database descriptors, loading the networks, building the virtual
database) is offline and not timed per query; the virtual database's build cost is reported from its
``virtual-db-report.json``. The downstream steps use the stored query features (the extraction is timed but its
output not used), so that the poses are the pipeline's: the bench checks its retrieval against the pairs files
and its inliers against the rows' logs. The first query (one more than ``--num_queries``) is a warm-up.
Shares are of the time summed over the subset; "rendering" is PR's sources + render, and the rendering and
RenderNet_L columns are PR's only. On a busy 2-core machine ``--threads 1`` is several times faster than torch's
default of 2 for every configuration (oversubscription): compare ratios within one run only.

    python -m bench.bench_localization --outputs OUT --dataset OUT/dataset [--num_queries 10] [--threads 1]
        [--repeats R] [--render_max_size PX] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
import uuid
from collections import defaultdict
from contextlib import ExitStack, contextmanager
from pathlib import Path
from unittest import mock

import h5py
import numpy as np
import torch

from hloc_rendernet import extract_features, filenames, localize, match_features, provenance
from hloc_rendernet import pose_refinement as pr
from hloc_rendernet.build_virtual_db import REPORT_FILE
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.io import list_h5_names, names_to_pair, open_h5, parse_retrieval, write_group
from hloc_rendernet.pairs_from_retrieval import apply_whitening, read_descriptors, top_pairs
from hloc_rendernet.teachers import get_model
from hloc_rendernet.teachers.global_descriptors import fit_pca_whitening
from pipelines.rendernet import row_dir, row_slug, trained_checkpoint

CONFIGS = ("Baseline", "VA", "VA + PR")
PR_ROW = "VA + PR (full RenderNet)"
VA_ROW = "VA (RenderNet)"
# columns of the table: (title, exclusive seconds of a query's step times)
STEPS = {
    "extraction": lambda t: t["extraction"],
    "retrieval": lambda t: t["retrieval"],
    "matching": lambda t: t["matching"] + t["pr_match"],
    "2D-3D": lambda t: t["localization"] - t["pnp"] - t["pr"],
    "PnP": lambda t: t["pnp"] + t["pr_pnp"],
    "rendering": lambda t: t["pr_sources"] + t["pr_render"],
    "RenderNet_L": lambda t: t["pr_describe"] - t["pr_sources"] - t["pr_render"],
}
PR_STEPS = {
    "sources": lambda t: t["pr_sources"],
    "render": lambda t: t["pr_render"],
    "RenderNet_L": lambda t: t["pr_describe"] - t["pr_sources"] - t["pr_render"],
    "match": lambda t: t["pr_match"],
    "PnP": lambda t: t["pr_pnp"],
    "refinement": lambda t: t["pr"],
}


class Clock:
    """Seconds per named step of one query: ``with clock("step"):`` adds to it (CUDA synchronised)."""

    def __init__(self, cuda: bool):
        self.t, self.cuda = defaultdict(float), cuda

    def sync(self):
        if self.cuda:
            torch.cuda.synchronize()

    @contextmanager
    def __call__(self, name: str):
        self.sync()
        start = time.perf_counter()
        try:
            yield
        finally:
            self.sync()
            self.t[name] += time.perf_counter() - start


VA_PR_TARGET = 1.3  # the cost target of VA + PR against the Baseline, ratio of the medians (docs/cost.md)


# ---------------------------------------------------------------------------------------------
# The folder's files


def _one(paths, what: str) -> Path:
    paths = sorted(paths)
    if len(paths) != 1:
        raise FileNotFoundError(f"expected one {what}, found {[str(p) for p in paths] or 'none'}")
    return paths[0]


def ablation_files(outputs: Path, virtual_dir: Path | None = None) -> dict:
    """The baseline's and the VA rows' files of an ablation folder, by the names pipelines.rendernet gives them."""
    outputs = Path(outputs)
    pairs = _one([p for p in outputs.glob("pairs-query-*.txt") if re.fullmatch(r"pairs-query-.+?\d+", p.stem)],
                 f"baseline pairs file pairs-query-GLOBALK.txt in {outputs}")
    global_, k = re.fullmatch(r"pairs-query-(.+?)(\d+)", pairs.stem).groups()
    features = _one(outputs.glob("feats-*.h5"), f"features file feats-*.h5 in {outputs}")
    local, resize_max = None, None
    for name, conf in extract_features.confs.items():
        m = re.fullmatch(re.escape(re.sub(r"-r\d+$", "", conf["output"])) + r"-r(\d+)", features.stem)
        if m:
            local, resize_max = name, int(m.group(1))
            break
    if local is None:
        raise ValueError(f"{features.name} is not the output of any local features conf "
                         f"{sorted(extract_features.confs)}")
    matches = _one(outputs.glob(f"matches-{local}-*_{pairs.stem}.h5"), f"baseline matches of {pairs.name}")
    matcher = matches.stem[len(f"matches-{local}-"):-len(f"_{pairs.stem}")]
    if matcher not in match_features.confs:
        raise ValueError(f"matcher {matcher!r} of {matches.name} is not a match_features conf")
    global_feats = _one([p for p in outputs.glob(f"global-feats-*{global_}.h5")], f"global features of {global_}")
    vdir = Path(virtual_dir) if virtual_dir else row_dir(outputs, PR_ROW)

    def logs(slug):
        return filenames.logs(filenames.results(outputs, local, matcher, global_, int(k), slug))
    return {"local": local, "resize_max": resize_max, "global": global_, "num_retrieved": int(k), "matcher": matcher,
            "baseline": {"features": features, "global_features": global_feats, "pairs": pairs,
                         "logs": logs("baseline")},
            "va": {"features": vdir / features.name, "global_features": vdir / global_feats.name,
                   "pairs": filenames.pairs(vdir, global_, int(k), "va"), "geometry": vdir / "virtual-geometry.h5",
                   "report": vdir / REPORT_FILE, "dir": vdir, "logs": logs(row_slug(VA_ROW))},
            "pr_logs": logs(row_slug(PR_ROW))}


def read_logs(path: Path) -> dict | None:
    """A row's JSON localization logs (None where absent or not ours, e.g. hloc's pickled ones)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------------------------
# The per-query steps (their database side prepared once)


class QueryFeatures:
    """extract_features for one image, without writing it: read, resize, describe, back to original pixels."""

    def __init__(self, conf: dict, image_dir: Path, device):
        self.model = get_model(conf["model"]["name"])(conf["model"]).eval().to(device)
        self.pre = {**extract_features.DEFAULT_PREPROCESSING, **conf.get("preprocessing", {})}
        self.image_dir, self.device = Path(image_dir), device

    @torch.no_grad()
    def __call__(self, name: str) -> dict:
        data = extract_features.load_image(self.image_dir / name, self.pre)
        image = torch.from_numpy(data["image"])[None].to(self.device)
        pred = {k: v[0].cpu().numpy() for k, v in self.model({"image": image}).items()}
        pred, _ = extract_features.to_original(pred, image.shape, data["original_size"])
        return extract_features.half(pred)


class Retrieval:
    """pairs_from_retrieval for one query: the database descriptors (whitened if asked) loaded once."""

    def __init__(self, global_features: Path, db_names: list[str], whiten: bool, whiten_reg: float = 0.1):
        self.db_names = np.array(db_names)
        db = read_descriptors(db_names, [Path(global_features)], {n: 0 for n in db_names})
        self.whitening = None
        if whiten:  # as pairs_from_retrieval.main(whiten=True): learned on all database descriptors
            mean, projection, _ = fit_pca_whitening(db.numpy(), dim=None, reg=whiten_reg)
            self.whitening = (mean, projection)
            db = apply_whitening(db, mean, projection)
        self.db = torch.nn.functional.normalize(db, dim=1)
        self.min_score = None if whiten else 0.0
        self.fd = open_h5(global_features, what="global features file")

    def __call__(self, query: str, k: int) -> list[str]:
        q = torch.from_numpy(self.fd[query]["global_descriptor"][()].astype(np.float32))[None]
        if self.whitening is not None:
            q = apply_whitening(q, *self.whitening)
        sim = torch.nn.functional.normalize(q, dim=1) @ self.db.T
        invalid = torch.from_numpy(self.db_names == query)[None]
        return [str(self.db_names[j]) for _, j in top_pairs(sim, invalid, k, self.min_score)]

    def close(self):
        self.fd.close()


class Matcher:
    """match_features for the pairs of one query, into an open (in-memory) matches file."""

    def __init__(self, conf: dict, features: Path, device):
        self.model = get_model(conf["model"]["name"])(conf["model"]).eval().to(device)
        self.fd, self.device = open_h5(features, what="features file"), device

    @torch.no_grad()
    def __call__(self, query: str, retrieved: list[str], out: h5py.File):
        for ref in retrieved:
            data = {k: v.to(self.device) for k, v in
                    {**match_features._read(self.fd, query, 0), **match_features._read(self.fd, ref, 1)}.items()}
            pred = self.model(data)
            write_group(out, names_to_pair(query, ref), {"matches0": pred["matches0"][0].cpu().short().numpy()})

    def close(self):
        self.fd.close()


class Config:
    """One configuration's database side: retrieval, matcher, features and matches files, 3D, localization conf
    (localize.confs["inloc"] over which its row's logged conf), refiner."""

    def __init__(self, name: str, files: dict, db_names: list[str], dataset, matcher_conf: dict, device,
                 loc_conf: dict, geometry: Path | None = None, refiner=None, whiten: bool = False,
                 points3d: Path | None = None):
        self.name, self.refiner, self.loc_conf = name, refiner, loc_conf
        self.retrieval = Retrieval(files["global_features"], db_names, whiten)
        self.matcher = Matcher(matcher_conf, files["features"], device)
        self.features = open_h5(files["features"], what="features file")
        self.matches = h5py.File(f"bench-{uuid.uuid4().hex}.h5", "w", driver="core", backing_store=False)
        self.db3d = localize.Database3D(dataset.world_xyz, geometry, points3d)
        self.pairs = parse_retrieval(files["pairs"]) if Path(files["pairs"]).exists() else {}

    def close(self):
        self.retrieval.close(), self.matcher.close(), self.features.close(), self.matches.close(), self.db3d.close()


# ---------------------------------------------------------------------------------------------
# Timing


class Bench:
    """The configurations of one run and the instrumentation of localize / PoseRefiner that times their pieces."""

    def __init__(self, dataset, extractor: QueryFeatures, configs: list[Config], k: int, cuda: bool):
        self.dataset, self.extractor, self.configs, self.k = dataset, extractor, configs, k
        self.cuda, self.clock, self.in_pr = cuda, Clock(cuda), False

    def _timed(self, fn, step: str, before=None):
        def wrapper(*args, **kwargs):
            if before is not None:
                before(*args)
            with self.clock(step() if callable(step) else step):
                return fn(*args, **kwargs)
        return wrapper

    @contextmanager
    def instrumented(self):
        """localize.estimate_pose (coarse and PR PnP) and the refiners' pieces timed into ``self.clock``."""
        with ExitStack() as stack:
            pnp = self._timed(localize.estimate_pose, lambda: "pr_pnp" if self.in_pr else "pnp")
            stack.enter_context(mock.patch.object(localize, "estimate_pose", pnp))
            stack.enter_context(mock.patch.object(pr, "render", self._timed(pr.render, "pr_render")))
            for cfg in self.configs:
                ref = cfg.refiner
                if ref is None:
                    continue

                def refine(*args, _orig=ref.refine, **kwargs):
                    self.in_pr = True
                    try:
                        with self.clock("pr"):
                            return _orig(*args, **kwargs)
                    finally:
                        self.in_pr = False

                def count_miss(name, _ref=ref):
                    if name not in _ref.provider.cache:
                        self.clock.t["pr_sources_missed"] += 1
                    self.clock.t["pr_sources_used"] += 1

                stack.enter_context(mock.patch.object(ref, "refine", refine))
                stack.enter_context(mock.patch.object(ref, "describe", self._timed(ref.describe, "pr_describe")))
                stack.enter_context(mock.patch.object(ref, "match", self._timed(ref.match, "pr_match")))
                stack.enter_context(mock.patch.object(ref.provider, "get",
                                                      self._timed(ref.provider.get, "pr_sources", count_miss)))
            yield

    def run(self, cfg: Config, query: str) -> dict:
        """One query through one configuration: step times (s), ``total``, and what came out."""
        self.clock = clock = Clock(self.cuda)
        camera = self.dataset.query_camera(query)
        clock.sync()
        start = time.perf_counter()
        with clock("extraction"):
            feats = self.extractor(query)
        with clock("retrieval"):
            retrieved = cfg.retrieval(query, self.k)
        with clock("matching"):
            cfg.matcher(query, retrieved, cfg.matches)
        with clock("localization"):
            log = localize.localize_query(query, camera, retrieved, cfg.db3d, cfg.features, cfg.matches,
                                          cfg.loc_conf, cfg.refiner)
        clock.sync()
        t = dict(clock.t)
        t["total"] = time.perf_counter() - start
        steps = {s: max(f(defaultdict(float, t)), 0.0) for s, f in STEPS.items()}
        out = {"query": query, "total": t["total"], "steps": steps, "raw": t,
               "num_keypoints": int(len(feats["keypoints"])), "retrieved": retrieved,
               "num_virtual": sum(r.startswith(localize.VIRTUAL_PREFIX) for r in retrieved),
               "same_retrieval": cfg.pairs.get(query) == retrieved if cfg.pairs else None,
               "success": bool(log["success"]), "num_inliers": int(log["num_inliers"])}
        if "refinement" in log:
            out["pr"] = {s: max(f(defaultdict(float, t)), 0.0) for s, f in PR_STEPS.items()}
            out["pr"].update(sources_missed=int(t.get("pr_sources_missed", 0)),
                             sources_used=int(t.get("pr_sources_used", 0)),
                             kept=any(r.get("kept") for r in log["refinement"]))
        return out


def _median(xs) -> float:
    return float(np.median(xs)) if len(xs) else float("nan")


def summarize(per_query: dict[str, list[dict]]) -> dict:
    """Median seconds per query, share of each step (of the summed time), ratios to the Baseline."""
    out = {}
    for name, runs in per_query.items():
        total = sum(r["total"] for r in runs)
        out[name] = {"median_s": _median([r["total"] for r in runs]), "mean_s": total / len(runs),
                     "share": {s: sum(r["steps"][s] for r in runs) / total for s in STEPS},
                     "median_step_s": {s: _median([r["steps"][s] for r in runs]) for s in STEPS},
                     "localized": sum(r["success"] for r in runs), "queries": len(runs),
                     "median_pairs": _median([len(r["retrieved"]) for r in runs]),
                     "median_virtual_pairs": _median([r["num_virtual"] for r in runs])}
        pr_runs = [r["pr"] for r in runs if "pr" in r]
        if pr_runs:
            out[name]["pr_median_s"] = {s: _median([p[s] for p in pr_runs]) for s in PR_STEPS}
            out[name]["pr_sources_missed"] = sum(p["sources_missed"] for p in pr_runs)
            out[name]["pr_sources_used"] = sum(p["sources_used"] for p in pr_runs)
            out[name]["pr_refined"] = len(pr_runs)
            out[name]["pr_kept"] = sum(p["kept"] for p in pr_runs)
    base = per_query["Baseline"]
    for name, runs in per_query.items():
        out[name]["ratio_of_medians"] = out[name]["median_s"] / out["Baseline"]["median_s"]
        out[name]["paired_median_ratio"] = _median([r["total"] / b["total"] for r, b in zip(runs, base)])
        out[name]["median_s_without_extraction"] = _median([r["total"] - r["steps"]["extraction"] for r in runs])
    for name in per_query:
        out[name]["ratio_without_extraction"] = (out[name]["median_s_without_extraction"]
                                                 / out["Baseline"]["median_s_without_extraction"])
    return out


def markdown(summary: dict, meta: dict) -> str:
    """The timing table, the PR pieces' table and the notes (ratios, target, checks, threads, load, offline cost)."""
    lines = ["| configuration | s / query (median) | x Baseline | " + " | ".join(STEPS) + " |",
             "|---" * (3 + len(STEPS)) + "|"]
    for name, s in summary.items():
        lines.append(f"| {name} | {s['median_s']:.3f} | {s['ratio_of_medians']:.2f} | "
                     + " | ".join(f"{100 * s['share'][k]:.0f}%" for k in STEPS) + " |")
    pr_rows = [(n, s) for n, s in summary.items() if "pr_median_s" in s]
    if pr_rows:
        lines += ["", "| PR pieces (median ms) | " + " | ".join(PR_STEPS) + " | source views read / used |",
                  "|---" * (2 + len(PR_STEPS)) + "|"]
        for n, s in pr_rows:
            lines.append(f"| {n} | " + " | ".join(f"{1000 * s['pr_median_s'][k]:.0f}" for k in PR_STEPS)
                         + f" | {s['pr_sources_missed']} / {s['pr_sources_used']} |")
    vapr = summary.get("VA + PR")
    runs = f" x {meta['repeats']} runs" if meta["repeats"] > 1 else ""
    paired = ", ".join(f"{n} {s['paired_median_ratio']:.2f}" for n, s in summary.items() if n != "Baseline")
    no_extraction = ", ".join(f"{n} {s['ratio_without_extraction']:.2f}" for n, s in summary.items()
                              if n != "Baseline")
    pairs = ", ".join(f"{n} {s['median_pairs']:.0f}" + ("" if n == "Baseline" else
                                                        f" ({s['median_virtual_pairs']:.0f} virtual)")
                      for n, s in summary.items())
    notes = ["", f"Shares: of each configuration's time summed over the {meta['num_queries']} queries{runs}; "
                 f"'x Baseline': ratio of the medians. Paired (per-query) median ratios: {paired}; without the "
                 f"query's feature extraction (ratio of the medians): {no_extraction}."]
    if vapr is not None:
        notes.append(f"Target VA + PR <= {VA_PR_TARGET} x Baseline: {vapr['ratio_of_medians']:.2f} "
                     f"({'met' if vapr['ratio_of_medians'] <= VA_PR_TARGET else 'NOT met'}).")
    notes.append("Localized: " + ", ".join(f"{n} {s['localized']}/{s['queries']}" for n, s in summary.items())
                 + f"; pairs per query (median): {pairs}.")
    if vapr is not None and "pr_refined" in vapr:
        notes.append(f"PR ran on {vapr['pr_refined']} query runs and kept the refined pose in {vapr['pr_kept']}.")
    notes.append(f"Checks: retrieval as in the pairs files {meta['checks']['retrieval']}; success and inliers as in "
                 f"the rows' logs {meta['checks']['logs']}.")
    notes.append(f"Device {meta['device']}, torch {meta['torch']} with {meta['threads']} threads, {meta['cpus']} CPUs; "
                 f"load average (1, 5, 15 min) {meta['loadavg_start']} at the start, {meta['loadavg_end']} at the end.")
    notes.append(f"Offline (not per query): virtual database of {meta['virtual_views']} views; {meta['build_cost']}.")
    return "\n".join(lines + notes)


def build_cost(report_path: Path) -> str:
    try:
        report = json.loads(Path(report_path).read_text())
    except (OSError, ValueError):
        return f"no {REPORT_FILE} in {Path(report_path).parent}"
    spv = report.get("seconds_per_view")
    if spv is None:
        return (f"build time not recorded ({REPORT_FILE}: {report.get('written')} views written, "
                f"{report.get('skipped_done')} already done: the report of a run that found the views built)")
    return f"{spv:.3f} s per virtual view ({report.get('written')} written by the run that built them)"


def main(outputs: Path, dataset_dir: Path | None = None, num_queries: int = 10, checkpoint: Path | None = None,
         seed: int = 0, json_path: Path | None = None, virtual_dir: Path | None = None, threads: int | None = None,
         device: str | None = None, dataset=None, repeats: int = 1,
         refine_overrides: dict | None = None) -> dict:
    """Time every query of a seeded subset through the three configurations; prints the table, returns
    {"meta", "summary", "per_query", "table"} (and writes it to json_path).

    repeats: runs of each query (each a sample of the medians; the PR source cache is then warmer than in a
    single pass). refine_overrides: PoseRefiner conf over the row's logged one (what-if timings).
    dataset: InLocDataset-like, as the pipeline ran with (default ``InLocDataset(dataset_dir, cache_dir=outputs)``).
    """
    outputs = Path(outputs)
    report = provenance.report_record(json_path, "bench_localization")  # a file not ours: refused before the work
    dataset_dir = Path(dataset_dir) if dataset_dir else outputs / "dataset"
    # by default the checkpoint the pipeline's VA + PR row used (its best, else its last: trained_checkpoint)
    checkpoint = Path(checkpoint) if checkpoint else trained_checkpoint(outputs, "finetune")
    if threads:
        torch.set_num_threads(threads)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cuda = device.type == "cuda"
    files = ablation_files(outputs, virtual_dir)
    for path in (files["va"]["features"], files["va"]["global_features"], files["va"]["geometry"]):
        if not path.exists():
            raise FileNotFoundError(f"{path} not found: run the VA rows of pipelines.rendernet into {outputs} first")
    if dataset is None:
        dataset = InLocDataset(dataset_dir, cache_dir=outputs)  # the pipeline's cutout pose cache
    db_names, virtual_names = dataset.database_names(), list_h5_names(files["va"]["geometry"])
    pr_logs, va_logs, base_logs = (read_logs(files[k] if k == "pr_logs" else files[k]["logs"])
                                   for k in ("pr_logs", "va", "baseline"))
    refine_conf = {**((pr_logs or {}).get("refinement") or {}), "matcher": files["matcher"],
                   **(refine_overrides or {}), "device": str(device)}
    # each configuration's PnP as its row ran (the VA rows' per-view hypotheses; localize_inloc's pooled RANSAC
    # for the Baseline, whose logged conf is hloc's where hloc localized it)
    va_conf = {**localize.confs["inloc"], **((pr_logs or va_logs or {}).get("conf") or {})}
    base_conf = {**localize.confs["inloc"], "ransac_seed": va_conf["ransac_seed"]}
    local_conf = extract_features.with_resize_max(extract_features.confs[files["local"]], files["resize_max"])
    matcher_conf = match_features.confs[files["matcher"]]

    refiner = pr.PoseRefiner(dataset, files["va"]["features"], checkpoint, refine_conf)
    # the real views' world points, once per database (offline, as localize.main does): the pipeline's file
    points3d = localize.db_points.main(files["baseline"]["features"], dataset.world_xyz, db_names,
                                       dataset_root=dataset.root)
    configs = [Config("Baseline", files["baseline"], db_names, dataset, matcher_conf, device, base_conf,
                      points3d=points3d),
               Config("VA", files["va"], db_names + virtual_names, dataset, matcher_conf, device, va_conf,
                      geometry=files["va"]["geometry"], whiten=True, points3d=points3d),
               Config("VA + PR", files["va"], db_names + virtual_names, dataset, matcher_conf, device, va_conf,
                      geometry=files["va"]["geometry"], refiner=refiner, whiten=True, points3d=points3d)]
    logs = {"Baseline": base_logs, "VA": va_logs, "VA + PR": pr_logs}
    bench = Bench(dataset, QueryFeatures(local_conf, dataset_dir, device), configs, files["num_retrieved"], cuda)

    queries = sorted(q for q in configs[0].pairs if q in set(dataset.query_names()))
    if not queries:
        raise ValueError(f"no query of {files['baseline']['pairs']} is in {dataset_dir}")
    rng = np.random.default_rng(seed)
    chosen = rng.choice(queries, min(num_queries + 1, len(queries)), replace=False).tolist()
    warmup, subset = chosen[0], (chosen[1:] if len(chosen) > 1 else chosen)
    loadavg_start = tuple(round(x, 2) for x in os.getloadavg())
    per_query = {c.name: [] for c in configs}
    with bench.instrumented():
        for cfg in configs:
            bench.run(cfg, warmup)
        for i, q in enumerate([q for q in subset for _ in range(repeats)]):
            for j in range(len(configs)):  # the order rotates from run to run
                cfg = configs[(i + j) % len(configs)]
                per_query[cfg.name].append(bench.run(cfg, q))
    loadavg_end = tuple(round(x, 2) for x in os.getloadavg())
    for cfg in configs:
        cfg.close()

    def agree(name, r):
        entry = ((logs[name] or {}).get("loc") or {}).get(r["query"])
        if entry is None:
            return None
        return entry["success"] == r["success"] and entry["num_inliers"] == r["num_inliers"]

    checks = {}
    for key, fn in (("retrieval", lambda n, r: r["same_retrieval"]), ("logs", agree)):
        vals = [fn(n, r) for n, runs in per_query.items() for r in runs]
        known = [v for v in vals if v is not None]
        checks[key] = f"{sum(known)}/{len(known)}" + (f" ({len(vals) - len(known)} without a reference)"
                                                      if len(known) < len(vals) else "")
    meta = {"outputs": str(outputs), "dataset": str(dataset_dir), "checkpoint": str(checkpoint),
            "num_queries": len(subset), "repeats": repeats, "seed": seed, "warmup": warmup, "queries": subset,
            "num_retrieved": files["num_retrieved"], "local": files["local"], "resize_max": files["resize_max"],
            "global": files["global"], "matcher": files["matcher"], "refinement": refiner.conf,
            "localization": {c.name: c.loc_conf for c in configs},
            "device": torch.cuda.get_device_name(device) if cuda else "cpu", "torch": torch.__version__,
            "threads": torch.get_num_threads(), "cpus": os.cpu_count(), "loadavg_start": loadavg_start,
            "loadavg_end": loadavg_end, "virtual_views": len(virtual_names),
            "build_cost": build_cost(files["va"]["report"]), "checks": checks}
    summary = summarize(per_query)
    table = markdown(summary, meta)
    runs = f" x {repeats} runs" if repeats > 1 else ""
    print(f"\nLocalization time per query: {outputs}, {len(subset)} queries (seed {seed}){runs}, "
          f"k = {files['num_retrieved']}, "
          f"{files['local']} r{files['resize_max']} + {files['matcher']}, {files['global']} retrieval, "
          f"PR rendered at {refiner.conf['render_max_size'] or 'the database views size in'} px "
          f"({refiner.conf['rounds']} round)\n")
    print(table)
    result = {"meta": meta, "summary": summary, "per_query": per_query, "table": table}
    if json_path is not None:
        provenance.write_text(Path(json_path), json.dumps(result, indent=1, default=float), report)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--outputs", type=Path, required=True, help="ablation output folder of pipelines.rendernet")
    parser.add_argument("--dataset", type=Path, help="InLoc-layout dataset (default OUTPUTS/dataset)")
    parser.add_argument("--num_queries", type=int, default=10, help="size of the seeded query subset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=1, help="runs of each query (interleaved)")
    parser.add_argument("--checkpoint", type=Path,
                        help="RenderNet checkpoint of PR (default: the fine-tuned one the pipeline trained in OUTPUTS)")
    parser.add_argument("--virtual_dir", type=Path, help="default OUTPUTS/virtual/rendernet-finetune")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--device", help="cuda or cpu (default: cuda where available)")
    parser.add_argument("--render_max_size", type=int,
                        help="PR's render_max_size instead of the row's (what-if: the poses then differ from the logs)")
    parser.add_argument("--json", type=Path, help="write per-query times and the summary here")
    args = parser.parse_args()
    main(args.outputs, args.dataset, args.num_queries, args.checkpoint, args.seed, args.json, args.virtual_dir,
         args.threads, args.device, repeats=args.repeats,
         refine_overrides={"render_max_size": args.render_max_size} if args.render_max_size else None)
