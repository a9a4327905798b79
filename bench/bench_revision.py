"""Does RenderNet_L's revision help? Rendered descriptors of held-out real cutouts against the teacher's.

The paper's claim (RenderNet, section III.B / the "w/o local" ablation): the local descriptors projected from
nearby real views get closer to what the teacher outputs on a real image of that viewpoint once RenderNet_L
revises them. Measured here where the truth is known: the *targets* are held-out real database cutouts (the
fine-tuning validation cutouts of :func:`hloc_rendernet.train_data._inloc_frames`: every ``val_frame_every``-th
cutout of the fine-tuning list, so a fine-tuned checkpoint never trained on them as targets); the *sources*
are other cutouts near each target, chosen as ``build_virtual_db`` chooses them
(:class:`~hloc_rendernet.virtual_sources.SourceProvider`, i.e. :func:`render.select_sources` re-ranked by
distance + angle, the target excluded); they are rendered into the target's exact pose (:func:`render.render`)
with the checkpoint's render conf, and at the projected keypoints we compare with the teacher (t) on the REAL
target image (XFeat's dense map of the cutout, made as SourceProvider makes a source's, sampled at the projected
keypoints with XFeat's sampler):

- ``projected (w/o local)``: ``render()['descriptors']``, the sources' own descriptors (the paper's "w/o local",
  build_virtual_db's ``projected`` mode);
- ``projected map F_p``: the rendered map F_p sampled at the keypoints with the same sampler (what RenderNet_L
  receives; an untrained residual RenderNet returns exactly this where F_p exists);
- ``RenderNet_L (<label>)``: the checkpoint's dense map sampled at the keypoints, through
  :class:`~hloc_rendernet.virtual_sources.Describer` (build_virtual_db's own code path);
- ``teacher (real image)``: the teacher's map of the real cutout sampled at the keypoints (the reference: its
  distances are 0, its matching numbers are the ceiling).

Metrics: cosine distance (1 - cos) and L2 distance of the L2-normalised descriptors to the teacher's, pooled over
all projected keypoints (mean, median); matching as localization sees it: each method's descriptors of the
projected keypoints matched (mutual NN, ``match_features``' NN-mutual matcher) against the teacher's *detected*
keypoints and descriptors of the real cutout (its group of features.h5, exactly what matching reads); a match is
correct when the real keypoint lies within ``--px`` pixels of the projected keypoint (the target pose is exact,
so that is its true correspondence). ``available`` counts the projected keypoints with a real keypoint within
``--px``: the most correct matches a view could give. Descriptors are cast to the features file's dtype first
(what build_virtual_db writes and matching reads).

Global: cosine of RenderNet_G's descriptor (in the database's space, as build_virtual_db makes it: raw targets
whitened with the database's fitted model, whitened ones checked with ``match_global_space``) to the global
descriptor of the real target in global-feats.h5, and R@1: the real target is the nearest of all real database
descriptors, and the rank of the real target among them (1: nearest); beside the fitted global model applied to
the projected features and to each checkpoint's revised ones (its dense map for gem, its local descriptors for VLAD:
``global_descriptor: teacher``). ``--global_model`` may be a model fitted elsewhere (train's generic
``global-teacher.npz``), with ``--global_features`` written by ``extract_global --fixed_model`` that same model.
Where a checkpoint's global space does not match the database's (``check_teachers``, ``global_target``,
``match_global_space`` of :mod:`~hloc_rendernet.compat` raise), only its local rows are reported, with the reason.

    python -m bench.bench_revision --dataset DIR --features DIR/feats.h5 --global_features DIR/global-feats.h5 \\
        --checkpoint pretrain/checkpoint_best.pt --checkpoint finetune/checkpoint_best.pt [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import random
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from hloc_rendernet import build_virtual_db as B
from hloc_rendernet import compat, filenames, logger
from hloc_rendernet import match_features, provenance
from hloc_rendernet import train as T
from hloc_rendernet.io import list_h5_names, open_h5, require_file
from hloc_rendernet.render import render
from hloc_rendernet.rendernet import load_checkpoint, load_model
from hloc_rendernet.teachers import get_model
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from hloc_rendernet.teachers.xfeat import sample_dense_descriptors
from hloc_rendernet.virtual_sources import LOCAL_DESCRIPTORS, Describer, SourceProvider, teacher_global

PROJECTED = "projected (w/o local)"
PROJECTED_MAP = "projected map F_p"
TEACHER = "teacher (real image)"
PROJECTED_GLOBAL = "global teacher on F_p (global_descriptor: teacher)"
REVISED_GLOBAL = "global teacher on {}'s output (global_descriptor: teacher)"


# ---------------------------------------------------------------------------------------------
# Targets and sources


def heldout_targets(names: Sequence[str], every: int) -> list[str]:
    """The fine-tuning validation cutouts of ``names``: the rule of :func:`train_data._inloc_frames`."""
    every = int(every)
    if every <= 0:
        raise ValueError("val_frame_every <= 0: fine-tuning holds no cutout out, there is no held-out target")
    return [n for i, n in enumerate(names) if i % every == every // 2]


def split_conf(checkpoints: Sequence[dict], overrides: dict) -> dict:
    """The fine-tuning list settings (names, floors, max_cutouts, val_frame_every): the command line's, else
    those of the first fine-tuned checkpoint, else train's defaults."""
    base = dict(T.default_conf["finetune"])
    tuned = [c for c in checkpoints if ((c.get("conf") or {}).get("finetune") or {}).get("dataset_dir")]
    if tuned:
        base.update(tuned[0]["conf"]["finetune"])
        for c in tuned[1:]:
            other = c["conf"]["finetune"]
            if any(other.get(k) != base.get(k) for k in ("names", "floors", "max_cutouts", "val_frame_every")):
                logger.warning("The fine-tuned checkpoints held out different cutouts; the first one's split is used.")
    out = {k: base.get(k) for k in ("dataset_dir", "names", "floors", "max_cutouts", "val_frame_every")}
    out.update({k: v for k, v in overrides.items() if v is not None})
    return out


class HeldOutSources(SourceProvider):
    """The SourceProvider of build_virtual_db whose candidates leave out ``exclude`` (the target itself, or more)."""

    exclude: frozenset = frozenset()

    def candidates(self, floor):
        names, poses = super().candidates(floor)
        keep = [i for i, n in enumerate(names) if n not in self.exclude]
        return [names[i] for i in keep], poses[keep]


# ---------------------------------------------------------------------------------------------
# Checkpoints


def load_rendernet(path: Path, features: Path, fref: dict, gmodel: Optional[GlobalModel], gm_path: Optional[Path],
                   device) -> tuple:
    """(net, ckpt, global target or None, why the global part is not comparable or None), as build_virtual_db."""
    require_file(Path(path), "RenderNet checkpoint")
    ckpt0 = load_checkpoint(path)
    if (ckpt0.get("model_conf") or {}).get("architecture") == "render_image":
        raise ValueError(f"{path} is a RenderImageNet checkpoint: this benchmark compares RenderNet_L's revision")
    net, ckpt = load_model(path)
    teachers = ckpt.get("teachers") if isinstance(ckpt.get("teachers"), dict) else {"local": ckpt.get("teachers")}
    local_only = {**ckpt, "teachers": {k: v for k, v in teachers.items() if k == "local"}}
    dummy = gmodel if gmodel is not None else GlobalModel({"name": "gem"})
    compat.check_teachers(local_only, Path(path), features, fref, dummy, gm_path, net.conf)  # local: must match
    target, why = None, None
    if gmodel is None:
        why = "no global features / fitted global model given"
    else:
        try:
            compat.check_teachers(ckpt, Path(path), features, fref, gmodel, gm_path, net.conf)
            target = compat.global_target(ckpt, net.conf, gmodel, None, path)
            if target == "whitened":
                compat.match_global_space(net, ckpt, gmodel, gm_path, path)
        except ValueError as e:
            target, why = None, str(e)
    return net.to(device).eval(), ckpt, target, why


def default_label(ckpt: dict, path: Path) -> str:
    stage = (ckpt.get("extra") or {}).get("stage")
    stage = {"pretrain": "pretrained", "finetune": "finetuned"}.get(stage, stage or Path(path).stem)
    return f"RenderNet_L ({stage})"


# ---------------------------------------------------------------------------------------------
# Metrics


def _normalize(d: np.ndarray) -> np.ndarray:
    d = d.astype(np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=0, keepdims=True), 1e-12)


def match_counts(matcher, desc: np.ndarray, kp: np.ndarray, real_desc: np.ndarray, real_kp: np.ndarray,
                 px: float) -> tuple[int, int]:
    """(mutual-NN matches, correct ones) of desc (D, M) at kp (M, 2) against the real keypoints."""
    data = {"descriptors0": torch.from_numpy(desc)[None], "descriptors1": torch.from_numpy(real_desc)[None],
            "keypoints0": torch.from_numpy(kp)[None], "keypoints1": torch.from_numpy(real_kp)[None]}
    with torch.no_grad():
        m0 = matcher(data)["matches0"][0].numpy()
    valid = m0 >= 0
    err = np.linalg.norm(real_kp[m0[valid]] - kp[valid], axis=1)
    return int(valid.sum()), int((err <= px).sum())


def _global_scores(acc: dict, glob: np.ndarray, real_global: tuple, name: str):
    """Cosine to the real target's global descriptor and the target's rank (1: nearest) among the real ones."""
    names, X = real_global
    sims = X @ glob.astype(np.float32)
    i = names.index(name)
    acc["cos"].append(float(sims[i]))
    acc["rank"].append(int((sims > sims[i]).sum()) + 1)


def _local_row(name: str, cos: list, l2: list, matches: list, correct: list, delta: list) -> dict:
    cos, l2, delta = (np.concatenate(x) if x else np.zeros(0) for x in (cos, l2, delta))
    n, c = np.asarray(matches, float), np.asarray(correct, float)
    stat = lambda f, x: float(f(x)) if len(x) else float("nan")  # noqa: E731
    return {"method": name, "cos_mean": stat(np.mean, cos), "cos_median": stat(np.median, cos),
            "l2_mean": stat(np.mean, l2), "l2_median": stat(np.median, l2),
            "delta_projected_median": stat(np.median, delta),
            "matches_per_view": stat(np.mean, n), "correct_per_view": stat(np.mean, c),
            "precision": float(c.sum() / n.sum()) if n.sum() else float("nan")}


# ---------------------------------------------------------------------------------------------
# Main


def main(dataset_dir: Optional[Path], features: Path, checkpoints: Sequence[Path],
         labels: Optional[Sequence[str]] = None, global_features: Optional[Path] = None,
         global_model: Optional[Path] = None, dataset=None,
         cache_dir: Optional[Path] = None, names: Optional[Sequence[str]] = None, floors=None,
         max_cutouts: Optional[int] = None, val_frame_every: Optional[int] = None, max_targets: Optional[int] = None,
         sources: str = "all", px: float = 4.0, conf: Optional[dict] = None, seed: int = 0,
         keep_descriptors: bool = False) -> dict:
    """Run the benchmark; returns the results (see :func:`format_tables`).

    dataset: an InLocDataset-like object (default ``InLocDataset(dataset_dir, cache_dir)``);
    names / floors / max_cutouts / val_frame_every: the fine-tuning cutout list and its split (default: the first
        fine-tuned checkpoint's ``conf['finetune']``, else train's defaults);
    max_targets: at most this many held-out targets (a seeded sample);
    sources: ``all`` (every other cutout of the floor, as build_virtual_db) or ``train`` (only the fine-tuning
        training cutouts, as train renders its validation targets);
    conf: build_virtual_db conf overrides (num_sources, max_distance, min_cos, angle_weight, render, ...);
    keep_descriptors: also return, per target, the keypoints, masks and descriptors of every method (not JSON).
    """
    random.seed(seed), np.random.seed(seed), torch.manual_seed(seed)
    conf = {**B.default_conf, **(conf or {})}
    if sources not in ("all", "train"):
        raise ValueError(f"sources must be 'all' or 'train', not {sources!r}")
    features = Path(features)
    require_file(features, "features file")
    fref = compat.reference_group(features, "features file", ("keypoints", "descriptors"))
    gmodel, gm_path, real_global = None, None, None
    if global_features is not None:
        global_features = Path(global_features)
        gm_path = Path(global_model) if global_model else filenames.global_model(global_features)
        require_file(gm_path, "fitted global model")
        gmodel = GlobalModel.load(gm_path)
    device = torch.device(conf["device"] or ("cuda" if torch.cuda.is_available() else "cpu"))

    # checkpoints, as build_virtual_db loads them
    nets = []
    for i, path in enumerate(checkpoints):
        net, ckpt, target, why = load_rendernet(path, features, fref, gmodel, gm_path, device)
        label = labels[i] if labels and i < len(labels) else default_label(ckpt, path)
        if why:
            logger.info("%s: global descriptors not compared: %s", label, why)
        nets.append({"label": label, "path": str(path), "ckpt": ckpt, "target": target, "global_skipped": why,
                     "describer": Describer("rendernet", net, gmodel, target, conf, device),
                     "render": {**((ckpt.get("conf") or {}).get("render") or {}), **conf["render"]}})
    if len({r["label"] for r in nets}) < len(nets):
        for r in nets:
            r["label"] = f"{r['label']} [{Path(r['path']).parent.name}/{Path(r['path']).name}]"
    render_confs = []
    for r in nets:
        if r["render"] not in render_confs:
            render_confs.append(r["render"])
    render_confs = render_confs or [dict(conf["render"])]

    if dataset is None:
        if dataset_dir is None:
            raise ValueError("Give dataset_dir or dataset")
        from hloc_rendernet.datasets.inloc import InLocDataset
        dataset = InLocDataset(Path(dataset_dir), cache_dir=cache_dir or features.parent)
    split = split_conf([r["ckpt"] for r in nets], {"names": names, "floors": floors, "max_cutouts": max_cutouts,
                                                    "val_frame_every": val_frame_every})
    if split.get("dataset_dir") and dataset_dir is not None and \
            Path(split["dataset_dir"]).resolve() != Path(dataset_dir).resolve():
        logger.warning("The checkpoint was fine-tuned on %s, this benchmark runs on %s: its held-out cutouts are "
                       "those of the same list rule, not necessarily cutouts it never saw.",
                       split["dataset_dir"], dataset_dir)
    split_names = list(split["names"]) if split["names"] else dataset.database_names(split["floors"])
    if split["max_cutouts"]:
        split_names = split_names[: int(split["max_cutouts"])]
    targets_all = heldout_targets(split_names, split["val_frame_every"])
    in_file = set(list_h5_names(features))
    missing = [n for n in targets_all if n not in in_file]
    if missing:
        logger.warning("%d held-out cutouts are not in %s (e.g. %s): left out.", len(missing), features, missing[0])
    targets = [n for n in targets_all if n in in_file]
    if max_targets is not None and len(targets) > max_targets:
        targets = sorted(random.Random(seed).sample(targets, int(max_targets)))
    if not targets:
        raise ValueError(f"No held-out target cutout in {features}")
    train_names = set(split_names) - set(targets_all)
    if global_features is not None:
        with open_h5(global_features, what="global features file") as fd:
            db = [n for n in dataset.database_names() if n in fd]
            real_global = (db, np.stack([fd[n]["global_descriptor"][()].astype(np.float32) for n in db]))

    provider = HeldOutSources(dataset, features, conf, device)
    projected_global = Describer("projected", None, gmodel, None, {**conf, "global_descriptor": "teacher"}, device) \
        if gmodel is not None else None
    matcher = get_model(match_features.confs["NN-mutual"]["model"]["name"])(
        match_features.confs["NN-mutual"]["model"]).eval()
    store = lambda d: compat.cast_like(d.astype(np.float32), fref["dtypes"], "descriptors").astype(np.float32)  # noqa: E731
    methods = [TEACHER] + [m for rc in range(len(render_confs)) for m in
                           ((PROJECTED, PROJECTED_MAP) if len(render_confs) == 1 else
                            (f"{PROJECTED} [render {rc}]", f"{PROJECTED_MAP} [render {rc}]"))] + \
        [r["label"] for r in nets]
    acc = {m: {"cos": [], "l2": [], "matches": [], "correct": [], "delta": []} for m in methods}
    glob_acc = {k: {"cos": [], "rank": []} for k in [PROJECTED_GLOBAL] + [r["label"] for r in nets if r["target"]]
                + [REVISED_GLOBAL.format(r["label"]) for r in nets]}
    per_view, kept, skipped, available, n_kp = [], {}, {}, [], []

    for name in targets:
        view = dataset.database_view(name)
        camera, T_cw = view.camera, np.asarray(view.cam_from_world, np.float64)
        real = provider.get(name)  # the teacher on the real cutout: features.h5 keypoints + XFeat's dense map
        provider.exclude = frozenset({name} | (set(dataset.database_names()) - train_names
                                               if sources == "train" else set()))
        try:
            src_names = provider.choose({"name": name, "cam_from_world": T_cw, "floor": view.name.split("/")[-3]})
        except ValueError as e:
            skipped[name] = str(e)
            continue
        srcs = [provider.get(n) for n in src_names]
        size = (int(camera["width"]), int(camera["height"]))
        real_kp = real.keypoints.cpu().numpy().astype(np.float32)
        real_desc = store(real.sparse_descriptors().cpu().numpy())
        row = {"name": name, "sources": src_names}
        for rc_i, rc in enumerate(render_confs):
            out = render(camera, T_cw, srcs, rc)
            M = len(out["keypoints"])
            if M == 0:
                skipped[name] = "no projected keypoint"
                break
            kp_t = out["keypoints"][None].float()
            kp = out["keypoints"].cpu().numpy().astype(np.float32)
            tch = _normalize(store(sample_dense_descriptors(real.dense[None].float(), kp_t, size)[0].cpu().numpy()))
            proj = _normalize(store(out["descriptors"].float().cpu().numpy()))
            pmap = _normalize(store(sample_dense_descriptors(out["features"][None].float(), kp_t, size)[0]
                                    .cpu().numpy()))
            descs = {}
            if rc_i == 0:
                descs[TEACHER] = tch
                near = (torch.cdist(torch.from_numpy(kp), torch.from_numpy(real_kp)).min(1).values <= px).numpy() \
                    if len(real_kp) else np.zeros(M, bool)
                available.append(int(near.sum()))
                n_kp.append(M)
                row.update({"keypoints": M, "available": int(near.sum())})
            suffix = "" if len(render_confs) == 1 else f" [render {rc_i}]"
            descs[PROJECTED + suffix], descs[PROJECTED_MAP + suffix] = proj, pmap
            for r in nets:
                if r["render"] != rc:
                    continue
                desc, glob, dense = r["describer"](out, camera)
                descs[r["label"]] = _normalize(store(desc))
                if r["target"] and real_global is not None:
                    _global_scores(glob_acc[r["label"]], glob, real_global, name)
                if real_global is not None:  # the global teacher over the revised features, whatever G learned
                    _global_scores(glob_acc[REVISED_GLOBAL.format(r["label"])], teacher_global(gmodel, desc, dense),
                                   real_global, name)
            if rc_i == 0 and projected_global is not None:
                _, glob, _ = projected_global(out, camera)
                _global_scores(glob_acc[PROJECTED_GLOBAL], glob, real_global, name)
            for m, d in descs.items():
                cos = (d * tch).sum(0)
                a = acc[m]
                a["cos"].append(1 - cos)
                a["l2"].append(np.linalg.norm(d - tch, axis=0))
                a["delta"].append(1 - (d * proj).sum(0))
                nm, nc = match_counts(matcher, d, kp, real_desc, real_kp, px)
                a["matches"].append(nm)
                a["correct"].append(nc)
                row[m] = {"cos_mean": float(np.mean(1 - cos)), "matches": nm, "correct": nc}
            if keep_descriptors:
                kept.setdefault(name, {"keypoints": kp, "features": out["features"].cpu().numpy(),
                                       "feature_mask": out["feature_mask"].cpu().numpy(),
                                       "teacher_dense": real.dense.cpu().numpy(), "size": size,
                                       "descriptors": {}})["descriptors"].update(descs)
        else:  # every render conf gave keypoints
            per_view.append(row)

    done = [v["name"] for v in per_view]
    if not done:
        raise ValueError(f"No held-out target could be rendered: {skipped}")
    results = {
        "features": str(features), "global_features": str(global_features) if global_features else None,
        "checkpoints": {r["label"]: r["path"] for r in nets},
        "split": {**{k: v for k, v in split.items() if k != "names"}, "cutouts": len(split_names),
                  "held_out": len(targets_all)},
        "sources": sources, "num_sources": conf["num_sources"], "px": px, "seed": seed,
        "local_descriptors": conf["local_descriptors"],
        "targets": done, "skipped": skipped, "keypoints_per_view": float(np.mean(n_kp)),
        "available_per_view": float(np.mean(available)),
        "local": [_local_row(m, **acc[m]) for m in methods],
        "global": [{"method": k, "cos_mean": float(np.mean(v["cos"])), "cos_median": float(np.median(v["cos"])),
                    "r1": float(np.mean(np.asarray(v["rank"]) == 1)), "rank_median": float(np.median(v["rank"])),
                    "views": len(v["cos"]), "database": len(real_global[0])}
                   for k, v in glob_acc.items() if v["cos"]],
        "global_skipped": {r["label"]: r["global_skipped"] for r in nets if r["global_skipped"]},
        "per_view": per_view,
    }
    if keep_descriptors:
        results["descriptors"] = kept
    return results


def format_tables(res: dict) -> str:
    lines = [f"\nRevision benchmark: {len(res['targets'])} held-out real cutouts as targets "
             f"(every {res['split']['val_frame_every']}-th of {res['split']['cutouts']} fine-tuning cutouts; "
             f"{len(res['skipped'])} skipped), {res['num_sources']} sources each ({res['sources']}), "
             f"{res['keypoints_per_view']:.0f} projected keypoints per view, "
             f"{res['available_per_view']:.0f} of them with a real detection within {res['px']:g} px.",
             "Distances to the teacher's descriptors on the real image at the projected keypoints; matches: "
             "mutual NN against the real image's detected features.h5 keypoints.",
             "", "| method | cos dist mean | cos dist median | L2 mean | L2 median | Δ vs projected (median) | "
             "matches / view | correct / view | precision |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["local"]:
        lines.append(f"| {r['method']} | {r['cos_mean']:.3f} | {r['cos_median']:.3f} | {r['l2_mean']:.3f} | "
                     f"{r['l2_median']:.3f} | {r['delta_projected_median']:.3f} | {r['matches_per_view']:.1f} | "
                     f"{r['correct_per_view']:.1f} | {100 * r['precision']:.1f}% |")
    if res["global"]:
        lines += ["", "Global: cosine to the real target's descriptor in global-feats.h5; R@1: the real target is "
                  f"the nearest of the {res['global'][0]['database']} real database descriptors; rank: its rank "
                  "among them.",
                  "", "| method | cos mean | cos median | R@1 | rank median |", "|---|---|---|---|---|"]
        for r in res["global"]:
            lines.append(f"| {r['method']} | {r['cos_mean']:.3f} | {r['cos_median']:.3f} | {100 * r['r1']:.0f}% | "
                         f"{r['rank_median']:.0f} |")
    for label, why in res["global_skipped"].items():
        lines.append(f"\n{label}: global part not compared: {why}")
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="InLoc-layout dataset root")
    parser.add_argument("--features", type=Path, required=True, help="the database's features.h5 (extract_features)")
    parser.add_argument("--global_features", type=Path, help="the database's global-feats.h5 (extract_global)")
    parser.add_argument("--global_model", type=Path, help="fitted global model (default: beside global_features)")
    parser.add_argument("--checkpoint", type=Path, action="append", default=[], help="RenderNet checkpoint (repeat)")
    parser.add_argument("--label", action="append", help="row label of each --checkpoint, in order")
    parser.add_argument("--cache_dir", type=Path, help="cutout pose cache (default: the features file's folder)")
    parser.add_argument("--floors", nargs="*", help="fine-tuning floors (default: the fine-tuned checkpoint's)")
    parser.add_argument("--max_cutouts", type=int, help="fine-tuning list length (default: the checkpoint's)")
    parser.add_argument("--val_frame_every", type=int, help="held-out rule (default: the checkpoint's, else 10)")
    parser.add_argument("--max_targets", type=int, help="at most this many held-out targets (seeded sample)")
    parser.add_argument("--sources", default="all", choices=["all", "train"])
    parser.add_argument("--num_sources", type=int, default=B.default_conf["num_sources"])
    parser.add_argument("--max_distance", type=float, default=B.default_conf["max_distance"])
    parser.add_argument("--local_descriptors", default=B.default_conf["local_descriptors"], choices=LOCAL_DESCRIPTORS,
                        help="RenderNet_L's descriptors at the projected keypoints (build_virtual_db's conf)")
    parser.add_argument("--px", type=float, default=4.0, help="a match is correct within this many pixels")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    report = provenance.report_record(args.json, "bench_revision")  # a file not ours: refused before the work
    torch.set_num_threads(args.threads)
    res = main(args.dataset, args.features, args.checkpoint, args.label, args.global_features, args.global_model,
               cache_dir=args.cache_dir, floors=args.floors, max_cutouts=args.max_cutouts,
               val_frame_every=args.val_frame_every, max_targets=args.max_targets, sources=args.sources, px=args.px,
               conf={"num_sources": args.num_sources, "max_distance": args.max_distance,
                     "local_descriptors": args.local_descriptors}, seed=args.seed)
    print(format_tables(res))
    if args.json:
        provenance.write_text(args.json, json.dumps(res, indent=1, default=float), report)
