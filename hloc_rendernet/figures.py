"""A figure like the RenderNet paper's Fig. 4: query, most similar virtual view (I_p), most similar real view.

    python -m hloc_rendernet.figures --dataset DIR --vdb OUT/virtual/rendernet-finetune --output OUT/fig4.png \\
        [--queries N | --query NAME ...] [--logs OUT/..._va-rendernet.txt_logs.json] \\
        [--pairs ... --matches ... --features ... --global_features ...] [--overwrite]

One row per query, three panels: ``[virtual view | query | real view]`` (the query in the middle, so that its
matches to both views are drawn as lines that cross no other panel). The virtual view is shown as its projected
colour image I_p, re-rendered from the source views stored in ``virtual-geometry.h5`` (:func:`render.render`;
black where no source point lands). The views are the first virtual and the first real view of the query's VA
retrieval list (the pairs file, best first); each is titled with its name, its rank in that list and its
retrieval score: the cosine in the PCA-whitened space of the VA retrieval, recomputed exactly as
:func:`pairs_from_retrieval.main` does with ``whiten`` (a whitening learned on all real and virtual database
descriptors of the global-feats file, with ``pairs_from_retrieval.main``'s ``whiten_reg``).

Matches (matches.h5) are drawn as lines. With the localization logs (``--logs``; by default the
``*_logs.json`` beside the row folder whose ``retrieval`` is this pairs file, a VA row's before a PR row's) a
match is green when it is an inlier of the PnP that pooled the retrieved views (its 3D point, per-pixel for a
real view and stored for a virtual one, reprojects within the PnP's RANSAC threshold under that PnP's pose:
the coarse pose for PR rows), red otherwise; views the PnP did not use (fewer than ``skip_matches``) have no
green. The panel gives the count and the log's per-view inlier count. Without logs, or for a query that failed,
all matches are drawn in yellow. Images are downscaled to ``panel_width`` x ``panel_height`` (letterboxed).
With ground truth (``--gt``; by default the dataset's ``query_poses.txt`` where it exists) a localized query's
title gives its pose error and the strictest threshold it is within, and the footer names the thresholds
(``thresholds``: :mod:`evaluate`'s, InLoc's by default, ``paper`` for the paper's printed ones).

Queries: by default the first ``num_queries`` of the pairs file (file order) that have both a real and a
virtual view among their retrieved views; a query without one is skipped with a log message saying which.
"""

from __future__ import annotations

import argparse
import inspect
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from . import build_virtual_db, evaluate, logger, pairs_from_retrieval, provenance
from .extract_features import read_image
from .geometry import pose_error, pose_matrix, qvec_to_rotmat, reprojection_inliers
from .io import list_h5_names, open_h5, parse_retrieval, read_matches, read_poses, require_file
from .localize import VIRTUAL_PREFIX, Database3D, ransac_max_error
from .render import render
from .teachers.global_descriptors import fit_pca_whitening
from .virtual_sources import SourceProvider

default_conf = {
    "num_queries": 4,
    "panel_width": 480,     # px of each panel (images are letterboxed into it)
    "panel_height": 360,
    "max_outliers": 150,    # red lines drawn at most per pair (a deterministic subsample); inliers all drawn
    "device": "cpu",        # rendering of I_p
    "render": {},           # render conf over the one the virtual database was built with
    "whiten_reg": None,     # None: pairs_from_retrieval.main's default (set it to that of an older retrieval)
    "thresholds": evaluate.DEFAULT_THRESHOLDS,  # those the captions judge poses by (with ground truth)
}
TITLE_H, GAP, FOOTER_H = 44, 8, 45
BACKGROUND = (48, 48, 48)
GREEN, RED, YELLOW, WHITE = (0, 200, 0), (0, 0, 230), (0, 220, 255), (255, 255, 255)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def figure_size(num_rows: int, conf: dict | None = None) -> tuple[int, int]:
    """(height, width) in pixels of a figure of num_rows rows."""
    c = {**default_conf, **(conf or {})}
    row = TITLE_H + c["panel_height"]
    return num_rows * row + (num_rows - 1) * GAP + FOOTER_H, 3 * c["panel_width"] + 2 * GAP


def _whiten_reg() -> float:
    return inspect.signature(pairs_from_retrieval.main).parameters["whiten_reg"].default


def retrieval_scores(global_features: Path, queries: list[str], db_names: list[str],
                     whiten_reg: float | None = None) -> np.ndarray:
    """Cosines (Q, N) of queries and db_names in the whitened space of the VA retrieval (whitening learned on
    db_names with whiten_reg, default pairs_from_retrieval.main's)."""
    paths = [Path(global_features)]
    name2file = {n: 0 for n in list_h5_names(global_features)}
    db = pairs_from_retrieval.read_descriptors(db_names, paths, name2file)
    q = pairs_from_retrieval.read_descriptors(queries, paths, name2file)
    reg = _whiten_reg() if whiten_reg is None else float(whiten_reg)
    mean, projection, _ = fit_pca_whitening(db.numpy(), dim=None, reg=reg)
    db, q = (pairs_from_retrieval.apply_whitening(x, mean, projection) for x in (db, q))
    return (q @ db.T).numpy()


def _find_one(folder: Path, pattern: str, what: str, exclude: str | None = None) -> Path:
    found = sorted(p for p in folder.glob(pattern) if not (exclude and exclude in p.name))
    if len(found) != 1:
        raise FileNotFoundError(f"{what}: expected one {pattern} in {folder}, found "
                                f"{[p.name for p in found] or 'none'}: pass it explicitly")
    return found[0]


def find_logs(outputs: Path, pairs: Path) -> Path | None:
    """The localization logs in outputs whose ``retrieval`` is pairs (a VA row's before a PR row's), or None."""
    candidates = []
    for p in sorted(Path(outputs).glob("*_logs.json")):
        try:
            head = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if Path(head.get("retrieval") or "").resolve() == Path(pairs).resolve():
            candidates.append((head.get("refinement") is not None, p))
    return min(candidates)[1] if candidates else None


def _geometry(fd, name: str) -> tuple[dict, np.ndarray, list[str]]:
    if name not in fd:
        raise KeyError(f"virtual view {name!r} is not in virtual geometry file {fd.filename}")
    g = fd[name]
    a = g["camera"].attrs
    model = a["model"].decode() if isinstance(a["model"], bytes) else str(a["model"])
    camera = {"model": model, "width": int(a["width"]), "height": int(a["height"]),
              "params": g["camera"][()].astype(np.float64).tolist()}
    sources = [s.decode() if isinstance(s, bytes) else str(s) for s in g["sources"][()]]
    return camera, g["cam_from_world"][()].astype(np.float64), sources


def render_projected_image(provider, camera: dict, cam_from_world: np.ndarray, sources: list[str],
                           render_conf: dict | None = None) -> np.ndarray:
    """I_p (H, W, 3) uint8 RGB of a virtual view, rendered from its source views."""
    with torch.no_grad():
        out = render(camera, cam_from_world, [provider.get(n) for n in sources], render_conf)
    img = out["image"].float().clamp(0, 1).permute(1, 2, 0).cpu().numpy()
    return (img * 255 + 0.5).astype(np.uint8)


def _inlier_mask(log: dict | None, view: str, kp_q: np.ndarray, kp_db: np.ndarray, m: np.ndarray,
                 db3d: Database3D, conf: dict) -> tuple[np.ndarray | None, int | None]:
    """(inlier mask (M,) of the matches m (M, 2) under the query's PnP pose or None, the log's inlier count)."""
    if log is None or not log.get("success"):
        return None, None
    entry = next((v for v in log.get("retrieved", []) if v["name"] == view), None)
    if entry is None:
        return None, None
    n_log = entry.get("inliers")
    if not entry.get("used") or len(m) == 0:
        return np.zeros(len(m), bool), n_log
    pose = log.get("coarse") or log  # the PnP that pooled the retrieved views (PR refines after it)
    T = pose_matrix(qvec_to_rotmat(pose["qvec"]), np.asarray(pose["tvec"], np.float64))
    xyz, valid = db3d.points(view, kp_db.astype(np.float64), m[:, 1])
    camera = log["camera"]
    inliers = reprojection_inliers(T, kp_q[m[:, 0]], np.where(valid[:, None], xyz, 0), camera,
                                   ransac_max_error(camera, conf))
    return valid & inliers, n_log


def _fit(image: np.ndarray, w: int, h: int) -> tuple[np.ndarray, float, tuple[int, int]]:
    """image (RGB) letterboxed into an (h, w, 3) BGR panel; returns (panel, scale, (x0, y0))."""
    ih, iw = image.shape[:2]
    s = min(w / iw, h / ih)
    nw, nh = max(1, round(iw * s)), max(1, round(ih * s))
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    panel = np.full((h, w, 3), BACKGROUND, np.uint8)
    x0, y0 = (w - nw) // 2, (h - nh) // 2
    panel[y0:y0 + nh, x0:x0 + nw] = small[:, :, ::-1]
    return panel, s, (x0, y0)


def _text(canvas, lines: list[str], x: int, y: int, width: int):
    for i, line in enumerate(lines):
        while len(line) > 4 and cv2.getTextSize(line, FONT, 0.45, 1)[0][0] > width - 8:
            line = "..." + line[4:]
        cv2.putText(canvas, line, (x + 4, y + 17 + 19 * i), FONT, 0.45, WHITE, 1, cv2.LINE_AA)


def _to_canvas(kp: np.ndarray, image_size, scale_img: float, image_shape, origin) -> np.ndarray:
    """Keypoints (hloc convention, in the features' image_size (w, h)) -> canvas pixel coordinates."""
    ih, iw = image_shape[:2]
    sx, sy = iw / float(image_size[0]), ih / float(image_size[1])
    x = ((kp[:, 0] + 0.5) * sx * scale_img - 0.5) + origin[0]
    y = ((kp[:, 1] + 0.5) * sy * scale_img - 0.5) + origin[1]
    return np.stack([x, y], 1)


def _draw_matches(canvas, p0: np.ndarray, p1: np.ndarray, inliers: np.ndarray | None, max_outliers: int):
    if inliers is None:
        order = [(np.arange(len(p0)), YELLOW)]
    else:
        out = np.flatnonzero(~inliers)
        if len(out) > max_outliers:
            out = out[np.linspace(0, len(out) - 1, max_outliers).round().astype(int)]
        order = [(out, RED), (np.flatnonzero(inliers), GREEN)]
    for idx, colour in order:
        target = canvas.copy() if colour == RED else canvas  # outliers half transparent, under the inliers
        for i in idx:
            a, b = tuple(int(round(v)) for v in p0[i]), tuple(int(round(v)) for v in p1[i])
            cv2.line(target, a, b, colour, 1, cv2.LINE_AA)
            cv2.circle(target, a, 2, colour, -1, cv2.LINE_AA)
            cv2.circle(target, b, 2, colour, -1, cv2.LINE_AA)
        if target is not canvas:
            cv2.addWeighted(target, 0.5, canvas, 0.5, 0, dst=canvas)


def _accuracy_caption(log: dict, T_gt: np.ndarray, thresholds) -> str:
    """E.g. "0.12 m, 3.1 deg: within (0.25 m, 10 deg)": a logged pose's error, the strictest threshold met."""
    dt, dr = pose_error(pose_matrix(qvec_to_rotmat(np.asarray(log["qvec"])), np.asarray(log["tvec"])), T_gt)
    met = [(t, r) for t, r in thresholds if dt < t and dr < r]
    t, r = met[0] if met else thresholds[-1]
    return f"{dt:.2f} m, {dr:.1f} deg: {'within' if met else 'beyond'} ({t:g} m, {r:g} deg)"


def select_queries(retrieval: dict[str, list[str]], queries: list[str] | None, num: int) -> list[str]:
    """The queries of the figure: the given ones, or the first num (file order) with a real and a virtual view;
    the others are skipped with a log message."""
    chosen = []
    for q in (queries if queries else list(retrieval)):
        if q not in retrieval:
            raise KeyError(f"query {q!r} has no retrieved views in the pairs file")
        r = retrieval[q]
        has_virtual = any(n.startswith(VIRTUAL_PREFIX) for n in r)
        has_real = any(not n.startswith(VIRTUAL_PREFIX) for n in r)
        if not (has_virtual and has_real):
            logger.info("Figure: query %s skipped: no %s view among its %d retrieved views.", q,
                        "virtual" if not has_virtual else "real", len(r))
            continue
        chosen.append(q)
        if not queries and len(chosen) >= num:
            break
    return chosen


def main(dataset_dir: Path | None, vdb: Path, output: Path, queries: list[str] | None = None,
         num_queries: int | None = None, pairs: Path | None = None, matches: Path | None = None,
         features: Path | None = None, global_features: Path | None = None, geometry: Path | None = None,
         logs: Path | None = None, conf: dict | None = None, dataset=None, gt: Path | None = None,
         overwrite: bool = False) -> Path:
    """Write the figure of a VA row's folder ``vdb`` (``OUT/virtual/<mode>-<checkpoint>``) to output (PNG).

    output carries a provenance sidecar (:func:`record`): an existing output of ours is redrawn (a figure of
    another record only with overwrite), a file without our record (a user's PNG) is refused before any work.

    The row's files are found in vdb unless given (pairs-query-va*.txt, matches*.h5, feats*.h5,
    global-feats*.h5, virtual-geometry.h5); logs: the localization logs (default: :func:`find_logs` in
    vdb/../..); dataset: an InLocDataset (default: one of dataset_dir, its pose cache in vdb/../..); gt: the
    ground-truth poses the captions give errors against (default: the dataset's query_poses.txt, if any).
    """
    conf = {**default_conf, **(conf or {})}
    if num_queries is not None:
        conf["num_queries"] = num_queries
    vdb = Path(vdb)
    if not vdb.is_dir():
        raise FileNotFoundError(f"virtual database folder not found: {vdb}")
    pairs = require_file(pairs or _find_one(vdb, "pairs-query-va*.txt", "VA pairs file"), "VA pairs file")
    matches = require_file(matches or _find_one(vdb, "matches*.h5", "matches file"), "matches file")
    features = require_file(features or _find_one(vdb, "feats*.h5", "features file"), "features file")
    global_features = require_file(global_features or _find_one(vdb, "global-feats*.h5", "global features file"),
                                   "global features file")
    geometry = require_file(geometry or vdb / build_virtual_db.GEOMETRY_FILE, "virtual geometry file")
    outputs = vdb.parent.parent
    logs = Path(logs) if logs is not None else find_logs(outputs, pairs)
    loc, loc_conf = {}, None
    if logs is not None:
        data = json.loads(require_file(logs, "localization logs").read_text())
        loc, loc_conf = data.get("loc", {}), {**data.get("conf", {})}
        logger.info("Figure: inliers from the PnP poses of %s.", logs)
    else:
        logger.info("Figure: no localization logs for %s: all matches drawn (no inliers).", pairs)
    if dataset is None:
        from .datasets.inloc import InLocDataset
        if dataset_dir is None:
            raise ValueError("figures.main needs dataset_dir or dataset")
        dataset = InLocDataset(dataset_dir, cache_dir=outputs)

    if gt is None and (Path(getattr(dataset, "root", "")) / "query_poses.txt").is_file():
        gt = Path(dataset.root) / "query_poses.txt"
    rec = record(vdb, gt, conf["thresholds"])
    provenance.prepare(output, rec, overwrite, "figure")  # before the drawing: a user's file is never replaced
    truth = {n.split("/")[-1]: T for n, T in read_poses(gt).items()} if gt is not None else {}
    _, thresholds = evaluate.resolve_thresholds(conf["thresholds"])

    retrieval = parse_retrieval(pairs)
    chosen = select_queries(retrieval, queries, int(conf["num_queries"]))
    if not chosen:
        raise ValueError(f"no query of {pairs} has both a real and a virtual view among its retrieved views: "
                         "nothing to draw")

    # the database of the VA retrieval: every real and virtual non-query view of the global-feats file
    query_set = set(retrieval) | set(dataset.query_names())
    virtual_names = list_h5_names(geometry)
    real_names = [n for n in list_h5_names(global_features)
                  if not n.startswith(VIRTUAL_PREFIX) and n not in query_set]
    db_names = real_names + virtual_names
    scores = retrieval_scores(global_features, chosen, db_names, conf["whiten_reg"])
    column = {n: j for j, n in enumerate(db_names)}

    provider = SourceProvider(dataset, features, build_virtual_db.default_conf, torch.device(conf["device"]))
    # I_p as the views were built (their report records the render conf; older reports do not: the defaults)
    report = vdb / build_virtual_db.REPORT_FILE
    built = (json.loads(report.read_text()).get("render") or {}) if report.is_file() else {}
    render_conf = {**built, **conf["render"]}
    W, H = conf["panel_width"], conf["panel_height"]
    fig_h, fig_w = figure_size(len(chosen), conf)
    canvas = np.full((fig_h, fig_w, 3), 0, np.uint8)
    db3d = Database3D(dataset.world_xyz, geometry)
    pnp_conf = {"ransac_max_error_at_4032": 48.0, **(loc_conf or {})}
    try:
        with open_h5(geometry, what="virtual geometry file") as geo, \
                open_h5(features, what="features file") as ff:
            for row, q in enumerate(chosen):
                r = retrieval[q]
                rank_v = next(i for i, n in enumerate(r) if n.startswith(VIRTUAL_PREFIX))
                rank_r = next(i for i, n in enumerate(r) if not n.startswith(VIRTUAL_PREFIX))
                s_row = [scores[row, column[n]] for n in r if n in column]
                if any(b > a + 1e-4 for a, b in zip(s_row, s_row[1:])):
                    logger.warning("Figure: the recomputed scores of %s do not follow the order of %s: was the "
                                   "retrieval run with another database or whiten_reg (here %s)?", q, pairs,
                                   conf["whiten_reg"] if conf["whiten_reg"] is not None else _whiten_reg())
                y0 = row * (TITLE_H + H + GAP)
                log = loc.get(q)
                q_img = read_image(dataset.image_path(q))
                v_name, r_name = r[rank_v], r[rank_r]
                camera, T, sources = _geometry(geo, v_name)
                v_img = render_projected_image(provider, camera, T, sources, render_conf)
                d_img = read_image(dataset.image_path(r_name))
                panels = {}
                for col, (name, img) in enumerate(((v_name, v_img), (q, q_img), (r_name, d_img))):
                    panel, s, (ox, oy) = _fit(img, W, H)
                    x0 = col * (W + GAP)
                    canvas[y0 + TITLE_H:y0 + TITLE_H + H, x0:x0 + W] = panel
                    panels[name] = (s, img.shape, (x0 + ox, y0 + TITLE_H + oy))
                kp_q = ff[q]["keypoints"][()].astype(np.float64)
                size_q = ff[q]["image_size"][()] if "image_size" in ff[q] else q_img.shape[1::-1]
                status = (f"localized, {log['num_inliers']} inliers" if log and log.get("success") else
                          "not localized" if log else "no localization log")
                if log and log.get("success") and Path(q).name in truth:
                    status += "; " + _accuracy_caption(log, truth[Path(q).name], thresholds)
                _text(canvas, [f"query {Path(q).name}", status], W + GAP, y0, W)
                for col, (name, rank) in ((0, (v_name, rank_v)), (2, (r_name, rank_r))):
                    kp = ff[name]["keypoints"][()].astype(np.float64)
                    size = ff[name]["image_size"][()] if "image_size" in ff[name] else panels[name][1][1::-1]
                    m, _ = read_matches(matches, q, name)
                    inl, n_log = _inlier_mask(log, name, kp_q, kp, m, db3d, pnp_conf)
                    what = f"{len(m)} matches" + (f", {int(inl.sum())} inliers" if inl is not None else "") + \
                           (f" (log {n_log})" if n_log is not None else "")
                    label = f"{Path(name).name}" + (" (I_p)" if col == 0 else "")
                    _text(canvas, [label, f"#{rank + 1} score {scores[row, column[name]]:.3f} | {what}"],
                          col * (W + GAP), y0, W)
                    p_q = _to_canvas(kp_q[m[:, 0]], size_q, *panels[q])
                    p_d = _to_canvas(kp[m[:, 1]], size, *panels[name])
                    _draw_matches(canvas, p_q, p_d, inl, conf["max_outliers"])
    finally:
        db3d.close()
    legend = ("green: PnP inliers, red: other matches" if logs is not None else "yellow: all matches (no logs)") \
        + "; score: whitened cosine of the VA retrieval, #k: rank; left: virtual view I_p, right: real view"
    # cv2's fonts have no degree sign
    accuracy = (f"pose errors against {Path(gt).name}, judged at {evaluate.thresholds_text(thresholds)}"
                if gt is not None else "no ground truth: no pose errors")
    _text(canvas, [legend, accuracy.replace("°", " deg")], 0, fig_h - FOOTER_H - 2, fig_w)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(output), canvas):
        raise OSError(f"could not write the figure to {output}")
    provenance.write_record(output, rec)
    logger.info("Figure of %d queries written to %s.", len(chosen), output)
    return output


def record(vdb: Path, gt: Path | None, thresholds) -> dict:
    """The provenance record of a figure: a report redrawn on every run (the record proves the file is ours)."""
    return provenance.make_record("figures", {"thresholds": thresholds},
                                  {"vdb": str(vdb), "gt": provenance.file_identity(gt)})


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="InLoc-layout dataset root")
    parser.add_argument("--vdb", type=Path, required=True, help="a VA row's folder OUT/virtual/<mode>-<checkpoint>")
    parser.add_argument("--output", type=Path, required=True, help="PNG path")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--queries", type=int, help=f"number of queries (default {default_conf['num_queries']})")
    group.add_argument("--query", nargs="+", help="query names")
    for name in ("pairs", "matches", "features", "global_features", "geometry", "logs"):
        parser.add_argument(f"--{name}", type=Path, help="default: found in the folder (see the module doc)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--whiten_reg", type=float, help="default: pairs_from_retrieval's (that of the retrieval)")
    parser.add_argument("--gt", type=Path, help="ground-truth poses (default: DATASET/query_poses.txt if present)")
    parser.add_argument("--thresholds", choices=sorted(evaluate.THRESHOLD_SETS), default=evaluate.DEFAULT_THRESHOLDS,
                        help="the thresholds the captions judge poses by (default: InLoc's)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a figure of ours of another record (never a file without our record)")
    args = parser.parse_args()
    main(args.dataset, args.vdb, args.output, queries=args.query, num_queries=args.queries, pairs=args.pairs,
         matches=args.matches, features=args.features, global_features=args.global_features,
         geometry=args.geometry, logs=args.logs, gt=args.gt,
         conf={"device": args.device, "whiten_reg": args.whiten_reg, "thresholds": args.thresholds},
         overwrite=args.overwrite)
