"""The data of distillation training (:mod:`hloc_rendernet.train`): posed frames with their teachers' outputs,
the targets' neighbours and sources, and the rendered batches.

A training pair is a *target* posed frame and ``num_sources`` nearby *source* frames. The sources' colours,
world XYZ and teacher outputs (XFeat dense map and keypoints) are projected into the target view with
:func:`hloc_rendernet.render.render_batch`, giving I_p and F_p; the teachers run on the real target image.
The frames are the ScanNet-layout sequences' (:func:`_scannet_frames`, pretraining) or the InLoc-layout
database cutouts (:func:`_inloc_frames`, fine-tuning), in a :class:`FrameSet`; a target's sources are drawn
uniformly (:func:`sample_sources`) among its neighbours (:func:`neighbour_candidates`), and :func:`make_batch`
renders them into the targets.

Image sizes. Frames are resized to ``data.image_size`` (W, H) (cameras scaled, XYZ nearest). XFeat runs on
that image resized to sides that are multiples of 32 (``network_size``), and the render's feature grid
follows it, so I_p and its mask are resized to that size (8h x 8w) before RenderNet (e.g. 320 x 240 -> 320 x
224): the dense maps of RenderNet, F_p and the teacher then share one grid.

Caching. Each frame's resized image, XYZ, XFeat outputs and global teacher descriptor live in an LRU of
``cache.max_frames`` frames (about 1.5 MB a frame at 320 x 240 plus the renderer's per-view cache), so memory
stays bounded whatever the dataset size. With a teacher cache (:class:`~hloc_rendernet.teacher_cache.TeacherCache`,
``cache.teacher``) the arrays a record is built from are kept on disk too: a frame is computed once, and an evicted
frame, or a frame of a later run, is loaded; without it an evicted frame is recomputed. Loaded or computed, a
record is built from the same arrays by the same code (:meth:`FrameSet.frame_arrays`, :meth:`FrameSet.record`).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from . import logger
from .datasets.scannet import list_scenes, resize_nearest
from .extract_features import read_image
from .geometry import scale_camera
from .render import SourceView, render_batch, select_sources
from .rendernet import network_inputs
from .teacher_cache import TeacherCache, global_model_id, view_check
from .teachers.global_descriptors import GlobalModel
from .train_losses import default_conf as default_loss_conf


# ---------------------------------------------------------------------------------------------
# Frames


class FrameSet:
    """Posed views (dataset :class:`~hloc_rendernet.datasets.base.View`) resized for training, with teachers.

    views: the views; groups: a group id per view (a scene; neighbours come from the same group);
    orders: the view's position in its sequence (frame_window); image_size: (W, H).
    ``record(i)`` -> dict: ``source`` (:class:`SourceView` of the resized frame with XFeat's raw dense map and
    keypoints, on ``device``), ``dense`` (n, h, w) the local teacher's map, ``global`` (m,) the global
    teacher's descriptor (once :meth:`set_global_model` was called), ``camera``, ``cam_from_world``.
    At most ``max_cached`` records are kept (least recently used evicted). ``disk``: a teacher cache the arrays
    of the records are loaded from and written to (:meth:`close` writes what is new); None: computed each time.
    """

    def __init__(self, views: Sequence, groups: Sequence[int], orders: Sequence[int], image_size, local_teacher,
                 device, max_cached: int = 256, disk: Optional[TeacherCache] = None):
        self.views, self.groups, self.orders = list(views), np.asarray(groups), np.asarray(orders)
        self.size = (int(image_size[0]), int(image_size[1]))
        self.teacher, self.device = local_teacher, torch.device(device)
        self.max_cached = max(int(max_cached), 1)
        self.global_model: Optional[GlobalModel] = None
        self.disk = disk
        self._global_id: Optional[str] = None
        self._cache: OrderedDict = OrderedDict()
        self.poses = np.stack([np.asarray(v.cam_from_world, np.float64) for v in self.views]) if self.views \
            else np.zeros((0, 4, 4))

    def __len__(self):
        return len(self.views)

    def camera(self, i: int) -> dict:
        cam = self.views[i].camera
        W, H = self.size
        return scale_camera(cam, W / cam["width"], H / cam["height"])

    @torch.no_grad()
    def teacher_outputs(self, i: int):
        """(resized image (H, W, 3) uint8, XFeat outputs on it with the dense map) of view i."""
        view = self.views[i]
        image = read_image(Path(view.image_path))
        W, H = self.size
        if image.shape[:2] != (H, W):
            interp = cv2.INTER_AREA if image.shape[1] > W else cv2.INTER_LINEAR
            image = cv2.resize(image, (W, H), interpolation=interp)
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float().div(255).to(self.device)
        return image, self.teacher({"image": x})

    def global_input(self, pred: dict):
        key = self.global_model.input_key if self.global_model is not None else "dense_descriptors"
        if key == "dense_descriptors":
            return pred["dense_descriptors"][0].float().cpu().numpy()
        valid = pred["scores"][0] > 0
        return pred["descriptors"][0][:, valid].float().cpu().numpy()

    def set_global_model(self, model: GlobalModel):
        self.global_model = model
        self._global_id = global_model_id(model) if self.disk is not None else None
        for i, rec in self._cache.items():
            rec["global"] = self._global_descriptor(rec["_input"], self.views[i].name)

    def _global_descriptor(self, x, name: str):
        desc = None
        if self.disk is not None:
            desc = self.disk.get_global(self._global_id, name, self.global_model.dim)
        if desc is None:
            desc = self.global_model([x])[0]
            if self.disk is not None:
                self.disk.put_global(self._global_id, name, desc, self.global_model)
        return torch.from_numpy(desc).to(self.device)

    def frame_arrays(self, i: int) -> dict:
        """The arrays view i's record is built from, numpy on the CPU: ``image`` (H, W, 3) uint8 resized, ``xyz``
        (H, W, 3) float32, and the local teacher's outputs on the image as it returns them, ``keypoints`` (N, 2),
        ``scores`` (N,), ``descriptors`` (n, N), ``dense`` (n, h, w); loaded from the teacher cache, else computed
        (and added to it)."""
        view = self.views[i]
        check = view_check(view, self.size) if self.disk is not None else None
        if check is not None:
            arrays = self.disk.get(view.name, check)
            if arrays is not None:
                return arrays
        image, pred = self.teacher_outputs(i)
        W, H = self.size
        xyz = np.asarray(view.world_xyz(), np.float32)
        if xyz.shape[:2] != (H, W):
            xyz = resize_nearest(xyz, W, H)
        arrays = {"image": image, "xyz": xyz, **{k: pred[p][0].cpu().numpy() for k, p in (
            ("keypoints", "keypoints"), ("scores", "scores"), ("descriptors", "descriptors"),
            ("dense", "dense_descriptors"))}}
        if check is not None:
            self.disk.put(view.name, arrays, check)
        return arrays

    def record(self, i: int) -> dict:
        i = int(i)
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        arrays = self.frame_arrays(i)
        view = self.views[i]
        camera = self.camera(i)
        pred = {k: torch.from_numpy(arrays[a])[None].to(self.device) for k, a in (
            ("keypoints", "keypoints"), ("scores", "scores"), ("descriptors", "descriptors"),
            ("dense_descriptors", "dense"))}  # the teacher's outputs, as it returned them
        src = SourceView.from_arrays(arrays["image"], arrays["xyz"], camera, view.cam_from_world, pred,
                                     name=view.name, device=self.device)
        x = self.global_input(pred)
        rec = {"source": src, "dense": pred["dense_descriptors"][0].float(), "camera": camera,
               "cam_from_world": np.asarray(view.cam_from_world, np.float64), "_input": x,
               "global": None if self.global_model is None else self._global_descriptor(x, view.name)}
        self._cache[i] = rec
        while len(self._cache) > self.max_cached:
            self._cache.popitem(last=False)
        return rec

    def close(self):
        """Write the frames computed since the last write to the teacher cache (if any) and close it."""
        if self.disk is not None:
            self.disk.close()


def neighbour_candidates(frames: FrameSet, i: int, allowed: np.ndarray, window: Optional[int],
                         max_distance: float, min_cos: float, pool: int) -> np.ndarray:
    """Indices (<= pool,) of the frames a target i may take sources from: same group, within ``window``
    positions, among ``allowed`` (bool mask), accepted by select_sources; never i itself. Empty if none."""
    ok = allowed & (frames.groups == frames.groups[i])
    if window is not None:
        ok &= np.abs(frames.orders - frames.orders[i]) <= window
    ok[i] = False
    cand = np.flatnonzero(ok)
    if len(cand) == 0:
        return cand
    try:
        sel = select_sources(frames.poses[i], frames.poses[cand], k=pool, max_distance=max_distance,
                             min_cos=min_cos, target_name=frames.views[i].name)
    except ValueError:
        return np.zeros(0, np.int64)
    return cand[sel]


def sample_sources(rng: np.random.Generator, candidates: np.ndarray, k: int) -> list[int]:
    """k sources drawn uniformly without replacement among the candidates (all of them if fewer)."""
    if len(candidates) <= k:
        return [int(c) for c in candidates]
    return [int(c) for c in rng.choice(candidates, k, replace=False)]


# ---------------------------------------------------------------------------------------------
# Batches


def make_batch(frames: FrameSet, targets: Sequence[int], sources: Sequence[Sequence[int]], render_conf: dict,
               max_keypoints: int = default_loss_conf["max_keypoints"]) -> dict:
    """Render the sources into the targets and stack what RenderNet and the loss need.

    Returns image (B, 3, 8h, 8w), image_mask (B, 1, 8h, 8w), features (B, n, h, w), feature_mask (B, 1, h, w),
    target_dense (B, n, h, w), target_global (B, m) (if a global model is set), target_image (B, 3, 8h, 8w) the
    real target image in [0, 1] at the network size (resized as XFeat resizes its input: target_dense is XFeat's
    map of exactly this image), and the projected keypoints of :func:`projected_keypoints`.
    """
    recs = [frames.record(t) for t in targets]
    srcs = [[frames.record(s)["source"] for s in ss] for ss in sources]
    out = render_batch([r["camera"] for r in recs], [r["cam_from_world"] for r in recs], srcs, render_conf)
    batch = network_inputs(out)  # at XFeat's network size (see the module docstring)
    h, w = batch["features"].shape[-2:]
    dense = torch.stack([r["dense"] for r in recs])
    if dense.shape[-2:] != (h, w):
        raise ValueError(f"teacher map {tuple(dense.shape[-2:])} and rendered grid {(h, w)} differ: use "
                         f"render conf feature_grid 'xfeat'")
    batch["target_dense"] = dense
    target = torch.stack([r["source"].image for r in recs]).float()
    if target.shape[-2:] != (8 * h, 8 * w):
        target = F.interpolate(target, (8 * h, 8 * w), mode="bilinear", align_corners=False)
    batch["target_image"] = target
    if all(r["global"] is not None for r in recs):
        batch["target_global"] = torch.stack([r["global"] for r in recs]).float()
    batch.update(projected_keypoints(out, [r["camera"] for r in recs], max_keypoints))
    return batch


def projected_keypoints(renders: list[dict], cameras: list[dict], max_keypoints: int) -> dict:
    """The renders' projected keypoints, padded: ``kp`` (B, K, 2) in target pixels, ``kp_descriptors``
    (B, n, K) the sources' descriptors carried to them, ``kp_valid`` (B, K) bool, ``kp_image_size`` (B, 2) (W, H);
    per target the ``max_keypoints`` highest scores."""
    kept = [torch.argsort(r["scores"].float(), descending=True)[:max_keypoints] for r in renders]
    K = max([len(k) for k in kept] + [1])
    n, device = renders[0]["descriptors"].shape[0], renders[0]["descriptors"].device  # the batch's device
    kp = torch.zeros(len(renders), K, 2, device=device)
    desc = torch.zeros(len(renders), n, K, device=device)
    valid = torch.zeros(len(renders), K, dtype=torch.bool, device=device)
    for b, (r, idx) in enumerate(zip(renders, kept)):
        kp[b, :len(idx)] = r["keypoints"][idx].float()
        desc[b, :, :len(idx)] = r["descriptors"][:, idx].float()
        valid[b, :len(idx)] = True
    size = torch.tensor([[float(c["width"]), float(c["height"])] for c in cameras], device=device)
    return {"kp": kp, "kp_descriptors": desc, "kp_valid": valid, "kp_image_size": size}


# ---------------------------------------------------------------------------------------------
# The stages' frames and splits


def _scannet_frames(conf: dict):
    d = conf["data"]
    root = Path(d["scannet_dir"])
    if d.get("synthetic"):  # generated if missing, resumed if unfinished, a no-op if complete
        from .datasets import synthetic
        syn = dict(d["synthetic"])
        logger.info("The synthetic dataset (%s) for %s.", syn, root)
        synthetic.main(root.parent, preset=syn.get("preset", "demo"), seed=int(syn.get("seed", 0)))
    scenes = list_scenes(root)
    views, groups, orders = [], [], []
    for g, scene in enumerate(scenes):
        ids = scene.frame_ids()[:: int(d["frame_step"])]
        if d["max_frames_per_scene"]:
            ids = ids[: int(d["max_frames_per_scene"])]
        for o, i in enumerate(ids):
            views.append(scene.view(i))
            groups.append(g)
            orders.append(o)
    groups, orders = np.asarray(groups), np.asarray(orders)
    if d["val_split"] == "scenes":
        names = [s.name for s in scenes]
        val_names = d["val_scenes"] or names[len(names) - int(d["val_num_scenes"]):]
        unknown = set(val_names) - set(names)
        if unknown:
            raise ValueError(f"data.val_scenes {sorted(unknown)} are not scenes of {root} ({names})")
        if len(val_names) >= len(names):
            raise ValueError(f"data.val_split 'scenes': {root} has {len(names)} scene(s), none would be left "
                             "for training; use val_split 'frames'")
        is_val = np.isin(np.asarray(names)[groups], val_names)
        val_sources = is_val  # a held-out scene is rendered from its own frames
    elif d["val_split"] == "frames":
        is_val = orders % int(d["val_frame_every"]) == int(d["val_frame_every"]) // 2
        val_sources = ~is_val  # held-out frames are rendered from the training frames
    else:
        raise ValueError(f"data.val_split must be 'scenes' or 'frames', not {d['val_split']!r}")
    return views, groups, orders, ~is_val, is_val, val_sources


def _inloc_frames(conf: dict, cache_dir: Path):
    from .datasets.inloc import InLocDataset
    f = conf["finetune"]
    dataset = InLocDataset(Path(f["dataset_dir"]), cache_dir=Path(f["pose_cache_dir"] or cache_dir))
    names = list(f["names"]) if f["names"] else dataset.posed_database_names(f["floors"])
    if f["max_cutouts"]:
        names = names[: int(f["max_cutouts"])]
    dataset.precompute_poses(names)
    views = [dataset.database_view(n) for n in names]
    n = len(views)
    every = int(f["val_frame_every"])
    is_val = (np.arange(n) % every == every // 2) if every > 0 else np.zeros(n, bool)
    return views, np.zeros(n, np.int64), np.arange(n), ~is_val, is_val, ~is_val
