"""RenderNet on an InLoc-layout dataset: virtual database, localization with VA and PR, the ablation table.

    # VA + PR with a trained checkpoint (real InLoc: writes the visuallocalization.net results file)
    python -m pipelines.rendernet --dataset DIR --outputs OUT --checkpoint CKPT [--no_pr] [--mode rendernet]
    # train (pretrain on DIR/scannet, fine-tune on the database), then every row of the paper's Table II
    python -m pipelines.rendernet --dataset DIR --outputs OUT --ablation

Steps of one VA row (``run_row``): the real database's features.h5 / global-feats.h5 (+ its fitted model) and the
baseline's matches are copied into the row's folder (virtual views are written *into* the features files, so each
ablation mode gets its own copy and the baseline files stay untouched), :mod:`build_virtual_db` adds the virtual
views, retrieval ranks real and virtual views together after a PCA whitening learned on both
(:func:`pairs_from_retrieval.main` with ``whiten``), :mod:`match_features` matches the new pairs only, and
:mod:`localize` pools real and virtual 2D-3D correspondences into one PnP, then refines with
:class:`~hloc_rendernet.pose_refinement.PoseRefiner` for the PR rows.

Rows (:data:`ROWS`) and their checkpoints: ``pretrain`` (RenderNet distilled on the ScanNet-layout sequences
only), ``finetune`` (then fine-tuned on the database cutouts), ``render_image`` (RenderImageNet, pretrained and
fine-tuned by the same script). The global teacher of training is the database's own fitted model (the VLAD
codebook and whitening that extract_global learned on the database), so that RenderNet_G of every checkpoint
outputs descriptors in the space of the real database's; fitting the teacher on database *images* is not
training RenderNet on them, and the ``w/o finetune`` network never saw a database cutout as a target. With
train's ``cache.teacher`` on (off by default), the training runs share one teacher cache (``OUTPUTS/teacher-cache``,
train's ``cache.dir``): the second run loads the frames' teacher outputs the first one computed
(:mod:`hloc_rendernet.teacher_cache`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from hloc_rendernet import (build_virtual_db, evaluate, extract_features, extract_global, filenames, hloc_va, localize,
                            logger, match_features, pairs_from_overlaps, pairs_from_retrieval, provenance, train)
from hloc_rendernet import virtual_views as vv
from hloc_rendernet.conf import merge_conf
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.io import list_h5_names
from hloc_rendernet.pose_refinement import PoseRefiner, default_conf as refine_defaults
from hloc_rendernet.teachers.local_teachers import find_local_teacher
from pipelines import inloc

# The VA rows' virtual-view global descriptor and PnP (the reasons beside their definitions in hloc_va, whose
# confs run the same rows from an hloc script)
TEACHER_GLOBAL, VA_LOCALIZATION = hloc_va.TEACHER_GLOBAL, hloc_va.VA_LOCALIZATION


@dataclass(frozen=True)
class Row:
    """One row of the ablation table.

    kind: ``stock`` (pipelines.inloc: hloc's localize_inloc where hloc is installed), ``baseline`` (the baseline's
    own files localized by our localize) or ``va`` (a virtual database: build_virtual_db's ``mode`` with the
    ``checkpoint`` trained for it, its ``build`` conf as (key, value) pairs, ``tag`` in its folder's name, PR when
    ``pr``, its ``retrieval`` of :data:`VA_RETRIEVALS`). pairs: ``retrieval`` (the baseline's) or ``oracle``
    (pairs_from_overlaps). pnp: ``stock`` (localize_inloc's pooled RANSAC) or ``va`` (:data:`VA_LOCALIZATION`).
    """

    kind: str
    mode: str | None = None
    checkpoint: str | None = None
    pr: bool = False
    build: tuple = ()
    tag: str = ""
    pairs: str = "retrieval"
    pnp: str = "va"
    retrieval: str = "joint"

    def __post_init__(self):
        if self.kind not in ("stock", "baseline", "va"):
            raise ValueError(f"row kind must be stock, baseline or va, not {self.kind!r}")
        if (self.kind == "va") != (self.mode is not None and self.checkpoint is not None):
            raise ValueError("a va row, and only a va row, has a mode and a checkpoint")


def _va(mode: str, checkpoint: str = "finetune", pr: bool = False, build: dict = TEACHER_GLOBAL, **kw) -> Row:
    return Row("va", mode, checkpoint, pr, tuple(sorted(build.items())), **kw)


ROWS = {
    "Baseline": Row("stock", pnp="stock"),
    "VA (RenderImageNet)": _va("render_image", "render_image", build={}),
    "VA (RenderNet)": _va("rendernet"),
    "VA + PR (full RenderNet)": _va("rendernet", pr=True),
    "VA (RenderNet w/o local)": _va("projected"),
    "VA (RenderNet w/o finetune)": _va("rendernet", "pretrain"),
    # not rows of the paper: retrieval of the virtual views by the learned RenderNet_G (the paper's design), and
    # the baseline with the VA rows' PnP
    "VA (RenderNet, learned RenderNet_G)": _va("rendernet", build={"global_descriptor": "rendernet_g"}, tag="-g"),
    "Baseline (per-view hypotheses)": Row("baseline"),
    # the other retrieval of VA (pairs_from_retrieval.augment): the Baseline's real top-k kept, the virtual views of
    # the joint ranking added (issue 13's va_retrieval: augment; the rows above are its "joint", the paper's)
    "VA (RenderNet, augmented retrieval)": _va("rendernet", retrieval="augment"),
    "VA + PR (full RenderNet, augmented retrieval)": _va("rendernet", pr=True, retrieval="augment"),
    # the stock Baseline's matching and pooled PnP on perfect retrieval: the num_retrieved cutouts that see most of
    # each query (query_overlaps.txt of a generated dataset; pairs_from_overlaps). Its gap to the Baseline is what
    # retrieval costs the Baseline (issue 13: the preset is tuned with the Baseline and this row only).
    "Baseline (oracle retrieval)": Row("baseline", pairs="oracle", pnp="stock"),
}
VA_RETRIEVALS = ("joint", "augment")
PAPER_ROWS = ("Baseline", "VA (RenderImageNet)", "VA (RenderNet)", "VA + PR (full RenderNet)",
              "VA (RenderNet w/o local)", "VA (RenderNet w/o finetune)")  # the paper's Table II
DEMO_ROWS = ("Baseline", "Baseline (per-view hypotheses)", "VA (RenderNet)", "VA + PR (full RenderNet)")
# where train_checkpoints trains each network in OUTPUTS: {checkpoint key: (run folder, stage)}
TRAINED = {"pretrain": ("train-rendernet", "pretrain"), "finetune": ("train-rendernet", "finetune"),
           "render_image": ("train-render-image", "finetune")}
# the training runs' shared teacher cache in OUTPUTS (train's cache.dir): RenderNet's and RenderImageNet's runs
# train on the same frames with the same teacher, so the second one loads the teacher outputs the first computed
TEACHER_CACHE = "teacher-cache"
TRAIN_CONF = Path(__file__).resolve().parents[1] / "confs" / "train_cpu.yaml"
RENDER_IMAGE_CONF = TRAIN_CONF.with_name("train_render_image_cpu.yaml")


def row_dir(outputs: Path, row: str) -> Path:
    """The folder of a VA row's virtual database (shared by the rows with the same mode, checkpoint and tag)."""
    spec = ROWS[row]
    return Path(outputs) / "virtual" / f"{spec.mode}-{spec.checkpoint}{spec.tag}"


def trained_checkpoint(outputs: Path, key: str) -> Path:
    """The checkpoint train_checkpoints leaves in OUTPUTS for ``key`` (the lowest validation loss of its stage)."""
    run, stage = TRAINED[key]
    return _best(Path(outputs) / run / stage)


def row_slug(row: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in row.lower()).strip("-").replace("--", "-")


def database_files(dataset: InLocDataset, outputs: Path, local: str = inloc.DEFAULTS["local"],
                   global_: str = inloc.DEFAULTS["global"], matcher: str = inloc.DEFAULTS["matcher"],
                   num_retrieved: int = inloc.DEFAULTS["num_retrieved"], resize_max: int | None = None,
                   overwrite: bool = False) -> dict:
    """The real database's hloc files (our steps, which reuse what their provenance records match: run after the
    baseline, they only return its paths): features, global features + fitted model, baseline pairs and matches."""
    db_names, query_names = dataset.database_names(), dataset.query_names()
    local_conf = extract_features.with_resize_max(extract_features.confs[local], resize_max)
    features = extract_features.main(local_conf, dataset.root, outputs, image_list=query_names + db_names,
                                     overwrite=overwrite)
    global_feats = extract_global.main(extract_global.confs[global_], dataset.root, outputs, db_list=db_names,
                                       query_list=query_names, local_features=features, overwrite=overwrite)
    pairs = filenames.pairs(outputs, global_, num_retrieved)
    if not (pairs.exists() and provenance.read_record(pairs) is not None
            and provenance.read_record(pairs).get("conf", {}).get("backend") == "hloc"):  # the hloc backend's: kept
        pairs_from_retrieval.main(global_feats, pairs, num_retrieved, query_list=query_names, db_list=db_names,
                                  overwrite=overwrite)  # reused under a matching record, a hand-made file refused
    matches = match_features.main(match_features.confs[matcher], pairs, features, outputs,
                                  matches=filenames.matches(outputs, local, matcher, pairs), overwrite=overwrite)
    return {"features": Path(features), "global_features": Path(global_feats),
            "global_model": filenames.global_model(global_feats),
            "pairs": pairs, "matches": Path(matches), "db_names": db_names, "query_names": query_names,
            "local": local, "global": global_, "matcher": matcher, "num_retrieved": num_retrieved}


def virtual_database(dataset: InLocDataset, files: dict, row_dir: Path, checkpoint: Path | None, mode: str,
                     build_conf: dict | None = None, virtual_conf: dict | None = None, overwrite: bool = False) -> dict:
    """Copies of the real files with the virtual views of ``mode`` added; returns the row's file paths.

    The copies carry the real files' provenance records; build_virtual_db appends its own to their ``derived``
    list, so a build with another checkpoint or conf is refused (or, with overwrite, its views replaced)."""
    row_dir.mkdir(parents=True, exist_ok=True)
    features = provenance.copy_file(files["features"], row_dir / files["features"].name, overwrite)
    global_feats = provenance.copy_file(files["global_features"], row_dir / files["global_features"].name, overwrite)
    provenance.copy_file(files["global_model"], row_dir / files["global_model"].name, overwrite)
    geometry = build_virtual_db.main(dataset.root, features, global_feats, checkpoint, row_dir, mode=mode,
                                     conf=build_conf, dataset=dataset, virtual_conf=virtual_conf, overwrite=overwrite)
    # the baseline's matches, kept while they were made from (an ancestor of) the row's features
    matches = provenance.copy_file(files["matches"], row_dir / files["matches"].name, overwrite,
                    kept=lambda old, src: old.get("conf_hash") == (src or {}).get("conf_hash")
                    and match_features.made_from(old, features) is None)
    return {"features": features, "global_features": global_feats, "matches": matches, "geometry": geometry,
            "virtual_names": list_h5_names(geometry)}


def va_pairs(files: dict, vdb: dict, row_dir: Path, retrieval: str = "joint", overwrite: bool = False) -> Path:
    """The retrieval pairs of a VA row: ``joint``, the top k of real + virtual views ranked together (whitened
    together); ``augment``, the Baseline's real top k plus the virtual views of the joint top k."""
    if retrieval not in VA_RETRIEVALS:
        raise ValueError(f"va retrieval must be one of {VA_RETRIEVALS}, not {retrieval!r}")
    pairs = filenames.pairs(row_dir, files["global"], files["num_retrieved"], "va")
    pairs_from_retrieval.main(vdb["global_features"], pairs, files["num_retrieved"], query_list=files["query_names"],
                              db_list=files["db_names"] + vdb["virtual_names"], whiten=True, overwrite=overwrite)
    if retrieval == "joint":
        return pairs
    augmented = filenames.pairs(row_dir, files["global"], files["num_retrieved"], "va-augment")
    return pairs_from_retrieval.augment(files["pairs"], pairs, augmented,
                                        overwrite=overwrite)


def localize_va(dataset: InLocDataset, files: dict, vdb: dict, row_dir: Path, results: Path,
                refiner: PoseRefiner | None = None, fallback: bool = False, loc_conf: dict | None = None,
                retrieval: str = "joint", overwrite: bool = False) -> Path:
    """Retrieval over real + virtual views (:func:`va_pairs`), matching of the new pairs, VA (+ PR) PnP.

    loc_conf: over :data:`localize.confs` ``inloc`` (e.g. ``ransac_seed``)."""
    pairs = va_pairs(files, vdb, row_dir, retrieval, overwrite)
    match_features.main(match_features.confs[files["matcher"]], pairs, vdb["features"], matches=vdb["matches"],
                        overwrite=overwrite)
    return localize.main(dataset.root, pairs, vdb["features"], vdb["matches"], results, dataset=dataset,
                         virtual_geometry=vdb["geometry"], refiner=refiner,
                         conf={**(loc_conf or {}), "fallback_to_retrieved": fallback}, overwrite=overwrite,
                         points3d=filenames.points3d(files["features"]))  # the real views': the baseline's


def localize_row(dataset: InLocDataset, files: dict, outputs: Path, row: str, checkpoints: dict, results: Path,
                 fallback: bool = False, refine_conf: dict | None = None, build_conf: dict | None = None,
                 virtual_conf: dict | None = None, loc_conf: dict | None = None, overwrite: bool = False) -> Path:
    """Localize every query as one row of :data:`ROWS` does, into ``results`` (a VA row's virtual database, in
    OUTPUTS/virtual, built or reused); returns ``results``. loc_conf: over :func:`localization_conf`."""
    spec = ROWS[row]
    loc_conf = {**localization_conf(row), **(loc_conf or {})}
    if spec.kind != "va":  # a baseline with our localize: the baseline's features and matches
        pairs = oracle_pairs(dataset, files, outputs, overwrite) if spec.pairs == "oracle" else files["pairs"]
        return localize.main(dataset.root, pairs, files["features"], files["matches"], results,
                             dataset=dataset, conf={**loc_conf, "fallback_to_retrieved": fallback},
                             overwrite=overwrite)
    ckpt = checkpoints.get(spec.checkpoint)
    vdir = row_dir(outputs, row)  # VA + PR shares the virtual database of the VA row
    vdb = virtual_database(dataset, files, vdir, ckpt, spec.mode, {**dict(spec.build), **(build_conf or {})},
                           virtual_conf, overwrite)
    refiner = PoseRefiner(dataset, vdb["features"], ckpt, refinement_conf(files, refine_conf)) if spec.pr else None
    return localize_va(dataset, files, vdb, vdir, results, refiner, fallback=fallback, loc_conf=loc_conf,
                       retrieval=spec.retrieval, overwrite=overwrite)


def localization_conf(row: str) -> dict:
    """The localize conf a row runs with: localize_inloc's pooled PnP for the stock Baseline, the VA rows' PnP
    (:data:`VA_LOCALIZATION`) for every other row."""
    return {**localize.confs["inloc"], **({} if ROWS[row].pnp == "stock" else VA_LOCALIZATION)}


def oracle_pairs(dataset: InLocDataset, files: dict, outputs: Path, overwrite: bool = False) -> Path:
    """The oracle retrieval's pairs (pairs_from_overlaps: the num_retrieved cutouts that see most of each query),
    matched into the baseline's matches file (a pair's matches depend on its two images only)."""
    overlaps = Path(dataset.root) / "query_overlaps.txt"
    if not overlaps.exists():
        raise FileNotFoundError(f"the oracle retrieval row needs {overlaps} (the generator's ground truth of "
                                "retrieval; the real InLoc has none)")
    pairs = filenames.oracle_pairs(outputs, files["num_retrieved"])
    pairs_from_overlaps.main(overlaps, pairs, files["num_retrieved"], query_list=files["query_names"],
                             db_list=files["db_names"], overwrite=overwrite)
    match_features.main(match_features.confs[files["matcher"]], pairs, files["features"], matches=files["matches"])
    return pairs


def refinement_conf(files: dict, refine_conf: dict | None = None) -> dict:
    """The PoseRefiner conf of a PR row: the defaults, ``refine_conf`` over them, the pipeline's matcher."""
    return {**refine_defaults, **(refine_conf or {}), "matcher": files["matcher"]}


def results_path(files: dict, outputs: Path, row: str) -> Path:
    """The results file of a row in OUTPUTS (:func:`hloc_rendernet.filenames.results`, the row's slug last)."""
    return filenames.results(outputs, files["local"], files["matcher"], files["global"], files["num_retrieved"],
                         row_slug(row))


def run_row(dataset: InLocDataset, files: dict, outputs: Path, row: str, checkpoints: dict, gt: Path | None,
            refine_conf: dict | None = None, build_conf: dict | None = None, virtual_conf: dict | None = None,
            thresholds: str = evaluate.DEFAULT_THRESHOLDS, strict: bool = False, overwrite: bool = False):
    """One row of :data:`ROWS` other than the stock Baseline; returns its evaluation (None without ground truth;
    thresholds, strict: the evaluation's; overwrite: see :func:`run`)."""
    results = localize_row(dataset, files, outputs, row, checkpoints, results_path(files, outputs, row),
                           fallback=gt is None, refine_conf=refine_conf, build_conf=build_conf,
                           virtual_conf=virtual_conf, overwrite=overwrite)
    if gt is None:
        logger.info("%s: no ground truth; submit %s to visuallocalization.net.", row, results)
        return None
    return evaluate.main(results, gt, name=row, json_path=outputs / "eval.json", thresholds=thresholds,
                         strict=strict, overwrite=overwrite)


def train_conf(dataset_dir: Path, global_model: Path, *overrides: dict | None, base: Path = TRAIN_CONF,
               local: str | None = None) -> dict:
    """The training conf of the ablation: ``base`` with the dataset's ScanNet-layout sequences for pretraining,
    its database for fine-tuning, the database's fitted global model as the global teacher and, where ``local``
    (an extract_features conf name, the pipeline's local features) is another teacher than ``base``'s, that
    conf's extractor as the local teacher; then each of ``overrides`` over it in turn
    (:func:`~hloc_rendernet.conf.merge_conf`, as train.load_conf merges)."""
    conf = train.load_conf(base)
    conf["data"].update(scannet_dir=str(Path(dataset_dir) / "scannet"), synthetic=None)
    conf["teachers"]["global"] = {"name": _model_kind(global_model), "model_path": str(global_model)}
    if local is not None:
        model = {k: v for k, v in extract_features.confs[local]["model"].items() if k != "dense"}
        if find_local_teacher(model["name"]) != find_local_teacher(conf["teachers"]["local"]["name"]):
            conf["teachers"]["local"] = model
    conf["finetune"].update(dataset_dir=str(dataset_dir), global_model_path=str(global_model),
                            pose_cache_dir=str(Path(global_model).parent))  # the pipeline's cutout pose cache
    for i, more in enumerate(overrides):
        conf = merge_conf(conf, more, f"training overrides {i + 1}", open_sections=("local", "global"))
    return conf


def _model_kind(global_model: Path) -> str:
    from hloc_rendernet.teachers.global_descriptors import GlobalModel
    return GlobalModel.load(global_model).kind


def train_checkpoints(dataset_dir: Path, outputs: Path, global_model: Path, overrides: dict | None = None,
                      render_image_overrides: dict | None = None, which=("pretrain", "finetune", "render_image"),
                      overwrite: bool = False, local: str | None = None) -> dict:
    """Train (or reuse: resumed from the last checkpoint) the networks of the ablation rows; returns
    {"pretrain", "finetune", "render_image"} -> checkpoint path (the lowest validation loss of each stage).
    A run folder of another conf is refused unless overwrite (:func:`train.main`); one of the same conf is resumed
    (bit-identical to training it again), also under overwrite."""
    out = {}
    if {"pretrain", "finetune"} & set(which):
        conf = train_conf(dataset_dir, global_model, overrides, local=local)
        _train(conf, outputs / TRAINED["finetune"][0], overwrite, outputs / TEACHER_CACHE)
        out.update({k: trained_checkpoint(outputs, k) for k in ("pretrain", "finetune")})
    if "render_image" in which:
        conf = train_conf(dataset_dir, global_model, overrides, render_image_overrides, base=RENDER_IMAGE_CONF,
                          local=local)
        _train(conf, outputs / TRAINED["render_image"][0], overwrite, outputs / TEACHER_CACHE)
        out["render_image"] = trained_checkpoint(outputs, "render_image")
    return out


def _train(conf: dict, run_dir: Path, overwrite: bool = False, cache_dir: Path | None = None):
    """Train, or resume an earlier run in run_dir (a finished one is then only reloaded); the teacher cache in
    cache_dir unless the conf names another (``cache.dir``: the same steps wherever it is)."""
    if cache_dir is not None and not conf["cache"]["dir"]:
        conf = {**conf, "cache": {**conf["cache"], "dir": str(cache_dir)}}
    train.main(conf, run_dir, resume=(run_dir / "pretrain" / train.CHECKPOINT).exists(), overwrite=overwrite)


def _best(stage_dir: Path) -> Path:
    best = stage_dir / train.BEST
    return best if best.exists() else stage_dir / train.CHECKPOINT


def run(dataset_dir: Path, outputs: Path, gt: Path | None = None, rows=tuple(ROWS), checkpoints: dict | None = None,
        train_overrides: dict | None = None, refine_conf: dict | None = None, build_conf: dict | None = None,
        virtual_conf: dict | None = None, thresholds: str = evaluate.DEFAULT_THRESHOLDS, strict: bool = False,
        overwrite: bool = False, **inloc_kwargs) -> dict:
    """The rows of the ablation table on one dataset; prints and returns {row: evaluation}.

    checkpoints: {"pretrain" | "finetune" | "render_image": path}; the missing ones the rows need are trained.
    thresholds, strict: the evaluation's (:func:`hloc_rendernet.evaluate.main`), the table's and Fig. 4's.
    inloc_kwargs: local, global_, matcher, num_retrieved, resize_max, backend (as pipelines.inloc.run).
    """
    dataset_dir, outputs = Path(dataset_dir), Path(outputs)
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise ValueError(f"unknown ablation rows {unknown} (known: {list(ROWS)})")
    gt = inloc.find_gt(dataset_dir, gt)
    backend = inloc_kwargs.pop("backend", None)  # the baseline's steps; VA / PR use ours on the same files
    # the reports this run rewrites at its end: a user's ablation.md / fig4.png is refused before any work
    outputs.mkdir(parents=True, exist_ok=True)
    table_rec = provenance.guard(outputs / "ablation.md", "ablation_table", {"gt": provenance.file_identity(gt)},
                                 conf={"thresholds": thresholds}, overwrite=overwrite,
                                 what="ablation table") if gt is not None else None
    with_fig = bool({"VA (RenderNet)", "VA + PR (full RenderNet)"} & set(rows))
    if with_fig:  # a user's fig4.png is never replaced
        from hloc_rendernet import figures
        provenance.prepare(outputs / "fig4.png", figures.record(row_dir(outputs, "VA (RenderNet)"), gt, thresholds),
                           overwrite, "figure")
    results = {}
    baseline = inloc.run(dataset_dir, outputs, gt, row="Baseline", backend=backend, thresholds=thresholds,
                         strict=strict, overwrite=overwrite, **inloc_kwargs) if "Baseline" in rows else None
    dataset = InLocDataset(dataset_dir, cache_dir=outputs)
    if baseline is not None:  # the other rows build on its files
        results["Baseline"], files = baseline.evaluation, baseline.files
    else:
        files = database_files(dataset, outputs, **{k: v for k, v in inloc_kwargs.items() if v is not None},
                               overwrite=overwrite)
    need = {ROWS[r].checkpoint for r in rows if ROWS[r].kind == "va"}
    checkpoints = dict(checkpoints or {})
    missing = tuple(sorted(need - set(checkpoints)))
    if missing:
        checkpoints.update(train_checkpoints(dataset_dir, outputs, files["global_model"], train_overrides,
                                             which=missing, overwrite=overwrite, local=files["local"]))
    for row in rows:
        if ROWS[row].kind != "stock":
            results[row] = run_row(dataset, files, outputs, row, checkpoints, gt, refine_conf, build_conf,
                                   virtual_conf, thresholds, strict, overwrite)
    if gt is not None:
        table = evaluate.markdown_table({r: v for r, v in results.items() if v is not None}, thresholds)
        provenance.write_text(outputs / "ablation.md", table + "\n", table_rec)
        print(table)
    if with_fig:  # Fig. 4 of the paper, from the VA row's folder (figures.main checks and records fig4.png)
        try:
            vdir = row_dir(outputs, "VA (RenderNet)")  # its joint retrieval (an augmented one may be beside it)
            figures.main(dataset_dir, vdir, outputs / "fig4.png", dataset=dataset, gt=gt,
                         pairs=filenames.pairs(vdir, files["global"], files["num_retrieved"], "va"),
                         conf={"thresholds": thresholds}, overwrite=overwrite)
        except provenance.ProvenanceError:
            raise
        except Exception as e:  # a by-product: never lose the table for it
            logger.warning("Fig. 4 not written (%s: %s).", type(e).__name__, e)
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="InLoc-layout dataset root")
    parser.add_argument("--gt", type=Path, help="ground-truth poses (default: DATASET/query_poses.txt if present)")
    parser.add_argument("--checkpoint", type=Path, help="fine-tuned RenderNet checkpoint (VA and VA + PR rows)")
    parser.add_argument("--pretrain_checkpoint", type=Path, help="RenderNet before fine-tuning (w/o finetune row)")
    parser.add_argument("--render_image_checkpoint", type=Path, help="RenderImageNet checkpoint")
    parser.add_argument("--rows", nargs="+", choices=list(ROWS),
                        help=f"default: all (--ablation) or {', '.join(DEMO_ROWS)}")
    parser.add_argument("--ablation", action="store_true", help="every row of the paper's Table II")
    parser.add_argument("--virtual_conf", type=Path, help="virtual views YAML (default confs/virtual_views.yaml)")
    args = inloc.add_arguments(parser).parse_args()
    ckpts = {k: v for k, v in (("finetune", args.checkpoint), ("pretrain", args.pretrain_checkpoint),
                               ("render_image", args.render_image_checkpoint)) if v is not None}
    rows = args.rows or (list(ROWS) if args.ablation else list(DEMO_ROWS))
    run(args.dataset, args.outputs, args.gt, rows, ckpts,
        virtual_conf=vv.load_conf(args.virtual_conf) if args.virtual_conf else None,
        local=args.local, global_=args.global_, matcher=args.matcher, num_retrieved=args.num_retrieved,
        resize_max=args.resize_max, backend=args.backend, thresholds=args.thresholds, strict=args.strict,
        overwrite=args.overwrite)
