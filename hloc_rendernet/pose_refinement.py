"""Pose refinement (PR) of the RenderNet paper: a virtual view rendered at the coarse pose, matched, PnP again.

For a query localized at a coarse cam_from_world T0:

1. render a virtual view at T0 with the query's camera scaled to ``render_max_size`` (long side; by default the
   database views' size): the sources
   are the real database views nearest to T0 (``SourceProvider.choose`` of :mod:`virtual_sources`, as
   :mod:`build_virtual_db` chooses them: camera centre within ``max_distance``, optical axes with cosine >=
   ``min_cos``, ranked by distance + ``angle_weight`` (1 - cos), ``num_sources`` of them; these keys and their
   defaults are the builder's), on the floor of the retrieved view that gave the most inliers;
2. describe its projected keypoints with RenderNet_L (``describe: rendernet``; ``projected`` keeps the sources'
   descriptors, for the ablation), exactly as :mod:`build_virtual_db` does;
3. match the query's local features against them with the pipeline's matcher (``matcher``: a
   :mod:`match_features` conf name, or an hloc ``match_features`` conf dict, whose model hloc loads and runs as
   its ``match_features`` does: :func:`hloc_plugin.hloc_matcher`);
4. PnP with the query's camera on the query keypoints and the virtual keypoints' 3D points.

Acceptance rule (``accept``): ``shared_inliers`` (default) scores the pose being refined and the refined one on
the same correspondences, the coarse PnP's pooled ones plus the rendered view's matches, by how many reproject
within the PnP's RANSAC threshold, and keeps the refined pose when it has strictly more. Both poses are judged on
the same evidence, so the rule does not depend on how many retrieved views the coarse PnP pooled, and it has no
constant to tune. ``inlier_ratio`` (the earlier default) keeps the refined pose when its own PnP has at least
``min_inlier_ratio`` (0.5) times the inliers of the pose it refines: it compares one rendered view's inliers with
those of up to k pooled views, so its constant depends on k. ``more_inliers`` asks for strictly more inliers than
the previous PnP; ``always`` keeps any successful refined pose (how the rules compared on the development set:
docs/design.md, "PR keeps the refined pose when the shared correspondences support it better").
``rounds`` repeats 1-4 from the pose kept (the paper: one round). Each round's log records the sources, the
matches, the inliers, the refined pose and whether it was kept.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .compat import check_teachers, reference_group
from .conf import merge_conf
from .geometry import reprojection_inliers, scale_camera
from .match_features import confs as match_confs
from .render import render
from .rendernet import checkpoint_teachers, load_model, network_inputs
from .teachers import get_model
from .virtual_sources import SourceProvider, rendernet_local_descriptors
from .virtual_sources import default_conf as source_conf

default_conf = {
    "rounds": 1,
    "accept": "shared_inliers",  # 'shared_inliers' | 'inlier_ratio' | 'more_inliers' | 'always' (module docstring)
    "min_inlier_ratio": 0.5,     # of 'inlier_ratio'
    "describe": "rendernet",    # 'rendernet' (RenderNet_L) | 'projected' (the sources' descriptors)
    "render_max_size": None,    # long side (px) of the virtual view at the coarse pose; None: the sources' (a
                                # larger view only magnifies them, and RenderNet_L's cost grows with its area)
    "matcher": "NN-mutual",     # a match_features conf name, or an hloc match_features conf (dict)
    "min_keypoints": 20,        # fewer projected keypoints: the round is skipped (logged)
    **source_conf,              # the sources and RenderNet_L's descriptors, as build_virtual_db's
    "render": {},               # render conf over the checkpoint's
    "device": None,
}
ACCEPT_RULES = ("inlier_ratio", "shared_inliers", "more_inliers", "always")


class PoseRefiner:
    """Renders, describes and matches a virtual view at a coarse pose; see the module docstring.

    dataset: InLocDataset-like (database_names, cutout_pose, database_view); features: the features.h5 of the
    real database (the sources' keypoints and descriptors); checkpoint: a RenderNet checkpoint (needed for
    ``describe: rendernet``).
    """

    def __init__(self, dataset, features: Path, checkpoint: Optional[Path], conf: Optional[dict] = None):
        conf = merge_conf(default_conf, conf, "pose refinement")
        if conf["accept"] not in ACCEPT_RULES:
            raise ValueError(f"pose refinement: accept must be one of {ACCEPT_RULES}, not {conf['accept']!r}")
        if conf["describe"] not in ("rendernet", "projected"):
            raise ValueError(f"pose refinement: describe must be 'rendernet' or 'projected', not {conf['describe']!r}")
        if not isinstance(conf["matcher"], dict) and conf["matcher"] not in match_confs:
            raise ValueError(f"pose refinement: unknown matcher {conf['matcher']!r} (known: {sorted(match_confs)}, "
                             "or an hloc match_features conf dict)")
        self.conf = conf
        self.checkpoint = None if checkpoint is None else Path(checkpoint)  # its sha256 goes to the results record
        self.device = torch.device(conf["device"] or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.net, ckpt = None, {}
        if conf["describe"] == "rendernet":
            if checkpoint is None or not Path(checkpoint).is_file():
                raise FileNotFoundError(f"pose refinement with RenderNet_L needs a RenderNet checkpoint; none at "
                                        f"{checkpoint}")
            self.net, ckpt = load_model(checkpoint)
            self.net = self.net.to(self.device).eval()
            # RenderNet_L revises the sources' descriptors read from features: they must be its teacher's, as the
            # query's descriptors it is matched with are (build_virtual_db's check, the global one aside)
            fref = reference_group(Path(features), "local features file", ("keypoints", "descriptors"))
            check_teachers(ckpt, self.checkpoint, Path(features), fref, None, None, self.net.conf,
                           check_global=False)
        self.render_conf = {**((ckpt.get("conf") or {}).get("render") or {}), **conf["render"]}
        provider_conf = {k: conf[k] for k in ("num_sources", "max_distance", "min_cos", "angle_weight",
                                              "source_cache", "source_resize_max")}
        self.provider = SourceProvider(dataset, features, provider_conf, self.device,
                                       checkpoint_teachers(ckpt).get("local"))
        self.hloc_matcher = isinstance(conf["matcher"], dict)
        if self.hloc_matcher:  # an hloc conf: hloc's model, loaded as hloc's match_features loads it
            from .hloc_plugin import hloc_matcher
            self.matcher = hloc_matcher(conf["matcher"]).eval().to(self.device)
        else:
            mconf = match_confs[conf["matcher"]]["model"]
            self.matcher = get_model(mconf["name"])(mconf).eval().to(self.device)

    def source_size(self, floor: Optional[str]) -> int:
        """The long side of the database views of a floor (of the first one: the cutouts share a camera)."""
        names, _ = self.provider.candidates(floor)
        if not names:
            raise ValueError(f"pose refinement: no posed database view on floor {floor}")
        cam = self.provider.dataset.cutout_pose(names[0])[0]
        return int(max(cam["width"], cam["height"]))

    @torch.no_grad()
    def describe(self, camera: dict, cam_from_world: np.ndarray, floor: Optional[str]) -> dict:
        """Render and describe a virtual view: keypoints (M, 2), descriptors (n, M), points3d (M, 3), sources."""
        view = {"name": "refinement", "camera": camera, "cam_from_world": cam_from_world, "floor": floor}
        names = self.provider.choose(view)
        out = render(camera, cam_from_world, [self.provider.get(n) for n in names], self.render_conf)
        kp = out["keypoints"].float()
        if self.net is not None and len(kp):
            inp = network_inputs([out], (camera["width"], camera["height"]))
            size = inp.pop("size")
            desc = rendernet_local_descriptors(self.net, self.net(inp), out, kp[None], size,
                                               self.conf["local_descriptors"])
        else:
            desc = out["descriptors"].float()
        return {"keypoints": kp, "descriptors": desc, "points3d": out["points3d"].cpu().numpy().astype(np.float64),
                "scores": out["scores"].float(), "sources": names}

    @torch.no_grad()
    def match(self, query: dict, virtual: dict, virtual_size) -> np.ndarray:
        """matches0 (N_query,) of the query's features against a described virtual view."""
        data = {"keypoints0": torch.as_tensor(query["keypoints"]).float()[None].to(self.device),
                "descriptors0": torch.as_tensor(query["descriptors"]).float()[None].to(self.device),
                "scores0": torch.as_tensor(query["scores"]).float()[None].to(self.device),
                "image_size0": torch.as_tensor(query["image_size"]).float()[None].to(self.device),
                "keypoints1": virtual["keypoints"][None].to(self.device),
                "descriptors1": virtual["descriptors"][None].to(self.device),
                "scores1": virtual["scores"][None].to(self.device),
                "image_size1": torch.tensor(virtual_size, dtype=torch.float32)[None].to(self.device)}
        if self.hloc_matcher:  # hloc's matchers read the image sizes from empty images (hloc's FeaturePairsDataset)
            for i in "01":
                w, h = (int(v) for v in data[f"image_size{i}"][0])
                data[f"image{i}"] = torch.empty((1, 1, h, w), device=self.device)
        return self.matcher(data)["matches0"][0].cpu().numpy()

    def refine(self, query: dict, camera: dict, cam_from_world: np.ndarray, num_inliers: int, floor: Optional[str],
               estimate_pose, pnp_conf: dict, pooled: Optional[dict] = None) -> tuple[np.ndarray, int, list[dict]]:
        """Rounds of refinement from (cam_from_world, num_inliers).

        query: the query's ``keypoints`` (N, 2) in the camera's pixels, ``descriptors`` (n, N), ``scores`` (N,),
        ``image_size`` (W, H); camera: the query's camera; estimate_pose: :func:`localize.estimate_pose`;
        pooled: the coarse PnP's correspondences ``points2d`` (P, 2), ``points3d`` (P, 3) and its ``max_error``
        (px), which ``accept: shared_inliers`` scores both poses on.
        Returns (the pose kept, its inliers, one log dict per round).
        """
        rule = self.conf["accept"]
        if rule == "shared_inliers" and pooled is None:
            raise ValueError("pose refinement: accept 'shared_inliers' needs the coarse PnP's correspondences "
                             "(pooled=...)")
        T, inl, logs = np.asarray(cam_from_world, np.float64), int(num_inliers), []
        size = self.conf["render_max_size"] or self.source_size(floor)
        s = size / max(camera["width"], camera["height"])
        vcam = scale_camera(camera, s) if s < 1 else dict(camera)
        for r in range(int(self.conf["rounds"])):
            start = time.perf_counter()
            log = {"round": r, "kept": False}
            logs.append(log)
            try:
                virtual = self.describe(vcam, T, floor)
            except ValueError as e:  # no database view near the pose: nothing to render from
                log.update(reason=f"no sources: {e}", time_s=time.perf_counter() - start)
                break
            M = len(virtual["keypoints"])
            log.update(sources=virtual["sources"], num_keypoints=M)
            if M < self.conf["min_keypoints"]:
                log.update(reason=f"{M} projected keypoints", time_s=time.perf_counter() - start)
                break
            m = self.match(query, virtual, (vcam["width"], vcam["height"]))
            idx_q = np.flatnonzero(m > -1)
            log["num_matches"] = int(len(idx_q))
            rendered2d, rendered3d = np.asarray(query["keypoints"], np.float64)[idx_q], virtual["points3d"][m[idx_q]]
            ret = estimate_pose(rendered2d, rendered3d, camera, pnp_conf)
            if ret is None:
                log.update(reason="PnP failed", num_inliers=0, time_s=time.perf_counter() - start)
                break
            T_new, inliers = ret
            n_new = int(inliers.sum())
            if rule == "shared_inliers":
                p2d = np.concatenate([pooled["points2d"], rendered2d])
                p3d = np.concatenate([pooled["points3d"], rendered3d])
                shared_prev, shared_new = (int(reprojection_inliers(P, p2d, p3d, camera, pooled["max_error"]).sum())
                                           for P in (T, T_new))
                log.update(shared_inliers=shared_new, previous_shared_inliers=shared_prev)
                keep = shared_new > shared_prev
            else:
                keep = rule == "always" or (n_new > inl if rule == "more_inliers"
                                            else n_new >= self.conf["min_inlier_ratio"] * inl)
            log.update(num_inliers=n_new, previous_inliers=inl, kept=bool(keep),
                       cam_from_world=T_new.tolist(), time_s=time.perf_counter() - start)
            if not keep:
                break
            T, inl = T_new, n_new
        return T, inl, logs
