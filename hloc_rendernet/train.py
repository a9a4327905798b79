"""Distillation training of RenderNet (section III.B of the RenderNet paper), and fine-tuning on a database.

    python -m hloc_rendernet.train --conf confs/train_cpu.yaml --output outputs/train [--resume] [--overwrite]
    python -m hloc_rendernet.train --conf confs/train_cpu.yaml --finetune datasets/demo   # + fine-tuning

A training pair is a *target* posed frame and ``num_sources`` nearby *source* frames. The sources' colours,
world XYZ and teacher outputs (XFeat dense map and keypoints) are projected into the target view with
:func:`hloc_rendernet.render.render_batch`, giving I_p and F_p; the teachers run on the real target image.
RenderNet is trained so that

    loss = global_weight * mean_b || G(I_p, F_p)_b - g_b ||^2
         + local_weight  * sum_{b,cells} M * || L(I_p, F_p) - D ||^2 / sum M

with ``g`` the global teacher's descriptor of the target image (L2-normalised, as is G), ``D`` XFeat's dense
map of the target image (both dense maps L2-normalised per cell first with ``loss.normalize_local``, the space
descriptors are compared in: sparse descriptors are the normalised map sampled at keypoints), and ``M`` the
render's ``feature_mask`` (cells that received projected features) dilated by ``loss.mask_dilation`` cells
(1 by default: a one-cell ring around the projected region, where RenderNet_L has to synthesise what the
sources do not cover, so keypoints at its border still get a learned descriptor).

``loss.local_at: keypoints`` trains the local descriptors in the form the virtual database uses them
(``local_descriptors`` of build_virtual_db): at the target's projected keypoints k (at most
``loss.max_keypoints``, the highest scores), with s() XFeat's sampler,

    local = mean_k || normalize(d_proj(k) + s(L)(k) - s(F_p)(k)) - s(D)(k) ||^2

where d_proj is the source's own descriptor carried to k (``loss.keypoint_form``: ``keypoint_correction``, the
default, takes L only where F_p exists, as build_virtual_db's form of that name). The cell loss trains the 1/8
map, while the database samples its change at keypoints and adds it to d_proj, a quantity the cell loss never
sees. ``loss.keypoint_loss: contrastive`` replaces the distance by a symmetric InfoNCE over the target's
keypoints (:func:`keypoint_contrastive`, ``loss.temperature``): each revised descriptor must be nearer its own
teacher descriptor than the other keypoints' ones, the decision nearest-neighbour matching makes; it then also
logs ``local_distance`` and ``local_projected_contrastive``. Every batch with projected keypoints also logs
``local_projected``, the same keypoint distance for d_proj itself (RenderNet_L unchanged): the revision helps
where ``local`` at keypoints falls below it. ``confs/train_cpu.yaml`` (the pipelines' conf) trains the
contrastive keypoint loss; ``default_conf`` and ``confs/train_paper.yaml`` keep the paper's cell loss.

Stages. ``pretrain`` (when ``data.scannet_dir`` is set): targets are the frames of ScanNet-layout sequences, the
sources are drawn *uniformly* among the target's neighbours (the paper's sampling): frames of the same scene
within ``frame_window`` frame indices that :func:`~hloc_rendernet.render.select_sources` accepts (camera centre
within ``max_distance``, optical axes with cosine >= ``min_cos``, the ``neighbour_pool`` nearest), never the
target itself. ``finetune`` (when ``finetune.dataset_dir`` is set, or ``--finetune DIR``): targets are the
InLoc-layout database cutouts, sources are other cutouts near them (select_sources with ``exclude`` = the
target: a target is never its own source), as the paper fine-tunes on the test database. Fine-tuning starts
from ``finetune.init`` (a checkpoint) or from the pretraining of the same run; each stage writes into its own
folder ``OUTPUT/{pretrain,finetune}/``: ``checkpoint_last.pt``, ``checkpoint_best.pt`` (lowest validation
loss), ``train_log.json`` (per-epoch train / validation losses), ``train_losses.png`` (those losses plotted per
epoch, rewritten with the log) and ``global-teacher.npz``.

Global teacher. ``teachers.global`` names a :class:`~hloc_rendernet.teachers.global_descriptors.GlobalModel`
(``gem`` by default: GeM over XFeat's dense map + PCA whitening; ``vlad`` also works). It is loaded from
``teachers.global.model_path`` when given, else fitted on (at most ``fit_max_frames`` of) the stage's training
targets and saved to the stage folder; resuming reloads that file, so the targets do not change. For
fine-tuning, ``finetune.global_model_path`` should be the database's own model (what ``extract_global`` wrote):
RenderNet_G must produce descriptors in the space the real database descriptors live in; without it one is
fitted on the fine-tuning cutouts. With ``gem``, RenderNet_G's head is the teacher's shape (``global_head_dim``
= 64): its FC is initialised with the teacher's whitening and frozen (``init_heads``), so the network learns the
whitening-independent pooled feature, and the FC is simply swapped for the database's whitening when
fine-tuning. RenderNet_L's last 1 x 1 conv is XFeat's (``block_fusion[2]``), frozen too. The teacher names in
the checkpoints are ``{"local": "xfeat", "global": "gem", "global_fitted_on": tag}``; a checkpoint whose
``local`` / ``global`` teacher differs from the conf's raises a ValueError when resumed or fine-tuned from.

Image sizes. Frames are resized to ``data.image_size`` (W, H) (cameras scaled, XYZ nearest). XFeat runs on
that image resized to sides that are multiples of 32 (``network_size``), and the render's feature grid
follows it, so I_p and its mask are resized to that size (8h x 8w) before RenderNet (e.g. 320 x 240 -> 320 x
224): the dense maps of RenderNet, F_p and the teacher then share one grid.

Caching. Each frame's resized image, XYZ, XFeat outputs and global teacher descriptor live in an LRU of
``cache.max_frames`` frames (about 1.5 MB a frame at 320 x 240 plus the renderer's per-view cache), so memory
stays bounded whatever the dataset size; evicted frames are recomputed.

Determinism and resume. Everything is seeded from ``seed``: the model's initialisation (torch), the epoch's
target order and each batch's sources (numpy generators derived from (seed, stage, epoch, batch), so a batch
does not depend on what ran before it), python's ``random``. Checkpoints hold the model, the optimizer, the
GradScaler, the step, the torch / numpy / python RNG states (as tensors), the epoch's partial loss sums and the
log, all readable with ``torch.load(weights_only=True)``; ``--resume`` continues from ``checkpoint_last.pt`` and
gives, on CPU, the same parameters as an uninterrupted run. ``train.max_steps`` stops a stage early (after that
many steps in total) without changing what the steps are, which is what interrupting a run means.

Run folders. ``train_conf.yaml`` carries a provenance sidecar (:func:`run_record`: the conf without the keys
that do not change what the steps are, :data:`RESUME_FREE`, and the identity of the init checkpoint and global
model files it names). A run folder of another record is refused, resumed or started over alike
(:class:`provenance.ProvenanceError`, one line with the first key that differs), unless ``overwrite``
(``--overwrite``), which deletes the run's checkpoints, logs and fitted teacher and starts it over; a folder
with checkpoints but no record of ours is never touched. The same record: resumed (``--resume``) or started over.

Devices. CUDA when available (``train.device: auto``), with mixed precision (``torch.autocast`` float16 +
``GradScaler``) when ``train.amp``; CPU otherwise (float32). Rendering runs on the same device.

RenderImageNet (``model: {architecture: render_image}``, confs/train_render_image_cpu.yaml). The same script,
pairs, batches, stages, checkpoints, resume and fine-tuning train the paper's ablation baseline
:class:`~hloc_rendernet.render_image_net.RenderImageNet` instead (the other ``model`` keys are its conf: channels,
levels, ...): from the same input (I_p, F_p and their masks) it synthesises the image, on which the local teacher
then runs (build_virtual_db's ``render_image`` mode). Its loss (:func:`render_image_loss`) is

    loss = image_weight   * mean_{b,c,pixels} | S - I |
         + feature_weight * sum_{b,cells} M * || X(S) - D ||^2 / sum M

with ``S`` the synthesised image and ``I`` the real target image at the network size (``target_image`` of
:func:`make_batch`: exactly the input XFeat's dense map D was computed on), L1 over *all* pixels (the holes of
I_p too: the network has to fill them, as RenderNet_L has to synthesise descriptors there), and ``X(S)`` XFeat's
dense map of the synthesised image, compared with D exactly as RenderNet_L's map is (per-cell L2 normalisation
with ``normalize_local``, the mask M = feature_mask dilated by ``mask_dilation``). The teacher is frozen but
differentiated through. Why both: what the virtual view is used for is the teacher's descriptors of S, and an L1
optimum is the conditional mean of the pixels (blurry where the sources disagree or leave holes) on which XFeat's
descriptors are not those of a real image; the feature term (a perceptual loss with the very teacher) asks
for what matters downstream, the L1 term keeps S an image (the feature term alone is blind to colour and
exposure, and XFeat's map is 1/8 resolution). ``loss.image_weight`` 1 and ``loss.feature_weight`` 0.1 by
default: on the demo, I_p's L1 is 0.14 - 0.20 over all pixels and its feature term about 0.4, so the feature term
starts at about a quarter of the L1 one: it steers S towards what XFeat sees in the real image without
dominating, which could make S drift away from an image towards whatever pattern gives XFeat the right map (a
chosen value, not a tuned one); ``feature_weight: 0`` is the pure image reconstruction (and skips the teacher's
forward and backward). There is no global loss: RenderImageNet's global descriptor is the global
teacher's on the teacher's output on S. The loss dict also holds, as metrics (no gradient), the L1 over the
valid pixels of I_p (``image_valid``) and the same L1 / feature terms of I_p itself (``ip_image``,
``ip_image_valid``, ``ip_feature``), so the log says whether S beats I_p. The global teacher is still fitted
(or loaded) and named in the checkpoints' ``teachers`` exactly as for RenderNet, since build_virtual_db checks
them against the database's files. A checkpoint of the other architecture given to resume or ``finetune.init``
raises a ValueError.

Python API: ``main(conf, output_dir, resume=False, finetune_dir=None) -> Path`` (the last stage's
``checkpoint_last.pt``), :func:`distillation_loss`, :func:`render_image_loss`, :func:`load_conf`,
:class:`FrameSet`.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import random
import time
from collections import OrderedDict
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
import yaml
from tqdm import tqdm

from . import logger, provenance
from .conf import merge_conf
from .datasets.scannet import list_scenes, resize_nearest
from .extract_features import read_image
from .extract_global import names_tag
from .geometry import scale_camera
from .render import SourceView, render_batch, select_sources
from .render_image_net import RenderImageNet
from .rendernet import (RenderNet, keypoint_descriptors, load_checkpoint, network_inputs, save_checkpoint,
                        whitening_head, xfeat_descriptor_head)
from .teachers import get_model
from .teachers.global_descriptors import GlobalModel
from .teachers.xfeat import sample_dense_descriptors

CHECKPOINT = "checkpoint_last.pt"
BEST = "checkpoint_best.pt"
LOG = "train_log.json"
LOSS_PLOT = "train_losses.png"  # beside the log: its losses per epoch (plot_losses)
GLOBAL_TEACHER = "global-teacher.npz"
STAGES = {"pretrain": 0, "finetune": 1}

default_conf = {
    "seed": 0,
    "data": {
        "scannet_dir": None,        # folder of ScanNet-layout scenes (sceneXXXX_YY/); None: no pretraining
        "synthetic": None,          # {preset, seed}: generate the synthetic dataset (its scannet/ folder) if missing
        "image_size": [320, 240],   # (W, H) frames are resized to
        "frame_step": 1,            # every n-th frame of a scene is used (targets and sources)
        "max_frames_per_scene": None,
        "num_sources": 4,           # sources per target (fewer where fewer neighbours qualify)
        "frame_window": 10,         # neighbours: within this many frame indices (after frame_step); None: any
        "max_distance": 1.5,        # metres between camera centres
        "min_cos": 0.5,             # cosine between optical axes
        "neighbour_pool": 8,        # sources drawn uniformly among the nearest this many qualifying neighbours
        "val_split": "scenes",      # "scenes": the last val_num_scenes scenes (or val_scenes); "frames": every
        "val_scenes": None,         #   val_frame_every-th frame is a validation target (never a training one)
        "val_num_scenes": 1,
        "val_frame_every": 5,
    },
    "render": {},                   # hloc_rendernet.render conf overrides
    "teachers": {
        "local": {"name": "xfeat", "max_keypoints": 1024, "detection_threshold": 0.05},
        "global": {"name": "gem", "model_path": None, "fit_max_frames": 2000},  # + GlobalModel conf keys
    },
    "model": {},                    # RenderNet conf overrides (descriptor_dim / global_dim are set from the teachers);
                                    #   {architecture: render_image, ...}: RenderImageNet and its conf instead
    "init_heads": True,             # copy the teachers' last layers into the heads ...
    "freeze_heads": True,           # ... and freeze them (the paper)
    "loss": {"global_weight": 1.0, "local_weight": 1.0, "mask_dilation": 1, "normalize_local": True,
             "local_at": "cells",     # "cells": || L - D || on the map; "keypoints": at the projected keypoints,
                                      #   in build_virtual_db's keypoint form (see the module docstring)
             "max_keypoints": 1024,   # projected keypoints per target for "keypoints" (the highest scores)
             "keypoint_form": "keypoint_correction",  # for "keypoints": build_virtual_db's local_descriptors
             "keypoint_loss": "distance",  # for "keypoints": "distance" (|| d - t ||^2) or "contrastive"
             "temperature": 0.05,     # of the contrastive loss's softmax over the target's keypoints
             "image_weight": 1.0, "feature_weight": 0.1},  # the last two: RenderImageNet only
    "train": {
        "epochs": 2,
        "pairs_per_epoch": 64,
        "batch_size": 4,
        "lr": 1e-4,
        "weight_decay": 0.0,
        "grad_clip": None,          # max gradient norm, None: no clipping
        "val_pairs": 16,
        "checkpoint_every": 50,     # steps (and at the end of every epoch)
        "max_steps": None,          # stop after this many steps of the stage (an interruption; None: all)
        "device": "auto",           # auto: cuda if available, else cpu
        "amp": True,                # mixed precision where available (CUDA)
        "num_threads": None,        # torch CPU threads (None: torch's default)
        "progress": True,           # tqdm bar
    },
    "cache": {"max_frames": 256},
    "finetune": {
        "dataset_dir": None,        # InLoc-layout dataset root; None: no fine-tuning
        "init": None,               # checkpoint to start from (None: this run's pretraining, else from scratch)
        "global_model_path": None,  # the database's global model (.npz of extract_global); None: fit one
        "floors": None,             # floors of the database used (None: all)
        "names": None,              # or an explicit list of cutout names
        "max_cutouts": None,        # first n cutouts (sorted names) only
        "image_size": None,         # None: data.image_size
        "num_sources": None,        # None: data.*
        "max_distance": 3.0,
        "min_cos": 0.5,
        "neighbour_pool": 8,
        "pose_cache_dir": None,     # folder of the cutout pose cache (None: the stage folder)
        "val_frame_every": 10,      # every n-th cutout is a validation target
        "epochs": 1,
        "pairs_per_epoch": 32,
        "batch_size": None,         # None: train.*
        "lr": None,
    },
}


def load_conf(conf=None) -> dict:
    """The full training conf: the defaults updated with a dict or a YAML file (unknown keys raise)."""
    if isinstance(conf, (str, Path)):
        path = Path(conf)
        if not path.is_file():
            raise FileNotFoundError(f"training conf not found: {path}")
        conf = yaml.safe_load(path.read_text()) or {}
    return merge_conf(default_conf, conf or {}, "train conf", open_sections=("local", "global"))  # teachers: own keys


# ---------------------------------------------------------------------------------------------
# Seeding


def seed_everything(seed: int):
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """torch / numpy / python RNG states as tensors (for a weights_only checkpoint)."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": torch.tensor([np_state[2], np_state[3]], dtype=torch.int64),
        "numpy_gauss": torch.tensor(np_state[4], dtype=torch.float64),
        "python": torch.tensor(py_state[1], dtype=torch.int64),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict):
    torch.set_rng_state(state["torch"])
    pos, has_gauss = (int(x) for x in state["numpy_pos"])
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss,
                         float(state["numpy_gauss"])))
    random.setstate((3, tuple(int(x) for x in state["python"]), None))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


# ---------------------------------------------------------------------------------------------
# Frames


class FrameSet:
    """Posed views (dataset :class:`~hloc_rendernet.datasets.base.View`) resized for training, with teachers.

    views: the views; groups: a group id per view (a scene; neighbours come from the same group);
    orders: the view's position in its sequence (frame_window); image_size: (W, H).
    ``record(i)`` -> dict: ``source`` (:class:`SourceView` of the resized frame with XFeat's raw dense map and
    keypoints, on ``device``), ``dense`` (n, h, w) the local teacher's map, ``global`` (m,) the global
    teacher's descriptor (once :meth:`set_global_model` was called), ``camera``, ``cam_from_world``.
    At most ``max_cached`` records are kept (least recently used evicted).
    """

    def __init__(self, views: Sequence, groups: Sequence[int], orders: Sequence[int], image_size, local_teacher,
                 device, max_cached: int = 256):
        self.views, self.groups, self.orders = list(views), np.asarray(groups), np.asarray(orders)
        self.size = (int(image_size[0]), int(image_size[1]))
        self.teacher, self.device = local_teacher, torch.device(device)
        self.max_cached = max(int(max_cached), 1)
        self.global_model: Optional[GlobalModel] = None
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
        for rec in self._cache.values():
            rec["global"] = self._global_descriptor(rec["_input"])

    def _global_descriptor(self, x):
        return torch.from_numpy(self.global_model([x])[0]).to(self.device)

    def record(self, i: int) -> dict:
        i = int(i)
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        image, pred = self.teacher_outputs(i)
        view = self.views[i]
        camera = self.camera(i)
        W, H = self.size
        xyz = np.asarray(view.world_xyz(), np.float32)
        if xyz.shape[:2] != (H, W):
            xyz = resize_nearest(xyz, W, H)
        src = SourceView.from_arrays(image, xyz, camera, view.cam_from_world, pred, name=view.name,
                                     device=self.device)
        x = self.global_input(pred)
        rec = {"source": src, "dense": pred["dense_descriptors"][0].float(), "camera": camera,
               "cam_from_world": np.asarray(view.cam_from_world, np.float64), "_input": x,
               "global": None if self.global_model is None else self._global_descriptor(x)}
        self._cache[i] = rec
        while len(self._cache) > self.max_cached:
            self._cache.popitem(last=False)
        return rec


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
# Batches and the loss


def make_batch(frames: FrameSet, targets: Sequence[int], sources: Sequence[Sequence[int]], render_conf: dict,
               max_keypoints: int = default_conf["loss"]["max_keypoints"]) -> dict:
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


def keypoint_distance(descriptors: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """mean over the valid keypoints of || d - t ||^2; descriptors, target (B, n, K) unit, valid (B, K)."""
    return ((descriptors - target) ** 2).sum(1)[valid].sum() / valid.sum().clamp(min=1)


def keypoint_contrastive(descriptors: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
                         temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE between the revised descriptors and the teacher's at the same keypoints, (B, n, K) unit.

    Each keypoint's descriptor must pick its own teacher descriptor among the target's other valid keypoints,
    and the other way round: the nearest-neighbour decision matching makes, which an L2 distance to the
    teacher does not see (a descriptor pulled toward the mean of its neighbours can get closer and less distinct).
    Mean over the valid keypoints of both directions' cross-entropies.
    """
    logits = torch.einsum("bnk,bnj->bkj", descriptors, target) / float(temperature)  # (B, K, K)
    pair = valid[:, :, None] & valid[:, None, :]
    logits = logits.masked_fill(~pair, float("-inf"))
    labels = torch.arange(logits.shape[-1], device=logits.device).expand(logits.shape[:2])
    rows = F.cross_entropy(logits[valid], labels[valid], reduction="sum")
    cols = F.cross_entropy(logits.transpose(1, 2)[valid], labels[valid], reduction="sum")
    return (rows + cols) / (2 * valid.sum().clamp(min=1))


def distillation_loss(pred: dict, batch: dict, conf: dict) -> dict:
    """Global, local and total distillation losses (scalars) of RenderNet's outputs on a batch.

    global: mean over the batch of || G - g ||^2 (both L2-normalised); local (``local_at: cells``): || L - D ||^2
    summed over channels, averaged over the cells of :func:`_local_mask`, L and D L2-normalised per cell first
    with ``normalize_local``; with ``local_at: keypoints`` see the module docstring. conf: the ``loss`` section.
    """
    conf = {**default_conf["loss"], **(conf or {})}
    g = ((pred["global_descriptor"].float() - batch["target_global"].float()) ** 2).sum(-1).mean()
    if conf["local_at"] not in ("cells", "keypoints"):
        raise ValueError(f"loss.local_at must be 'cells' or 'keypoints', not {conf['local_at']!r}")
    if conf["keypoint_loss"] not in ("distance", "contrastive"):
        raise ValueError(f"loss.keypoint_loss must be 'distance' or 'contrastive', not {conf['keypoint_loss']!r}")
    out = {}
    has_keypoints = "kp" in batch and bool(batch["kp_valid"].any())
    if has_keypoints:
        kp, valid, size = batch["kp"], batch["kp_valid"], batch["kp_image_size"]
        target = sample_dense_descriptors(batch["target_dense"].float(), kp, size)
        projected = F.normalize(batch["kp_descriptors"].float(), dim=1)
        out["local_projected"] = keypoint_distance(projected, target, valid)
    if conf["local_at"] == "cells":
        loc = _masked_cell_l2(pred["dense_descriptors"].float(), batch["target_dense"].float(),
                              _local_mask(batch, conf), conf["normalize_local"])
    elif has_keypoints:
        revised = keypoint_descriptors(pred["dense_descriptors"].float(), batch["features"].float(),
                                       batch["feature_mask"].float(), projected, kp, size, conf["keypoint_form"])
        if conf["keypoint_loss"] == "distance":
            loc = keypoint_distance(revised, target, valid)
        else:
            loc = keypoint_contrastive(revised, target, valid, conf["temperature"])
            with torch.no_grad():  # the reference in the loss's own terms, and the distance it trades
                out["local_projected_contrastive"] = keypoint_contrastive(projected, target, valid,
                                                                          conf["temperature"])
                out["local_distance"] = keypoint_distance(revised, target, valid)
    else:
        loc = pred["dense_descriptors"].float().sum() * 0.0  # no projected keypoint in the batch: no local term
    total = conf["global_weight"] * g + conf["local_weight"] * loc
    return {"total": total, "global": g, "local": loc, **out}


def _local_mask(batch: dict, conf: dict) -> torch.Tensor:
    """The cells of the local terms (B, 1, h, w): the render's feature_mask dilated by ``mask_dilation`` cells."""
    M = batch["feature_mask"].float()
    r = int(conf["mask_dilation"])
    return F.max_pool2d(M, 2 * r + 1, stride=1, padding=r) if r > 0 else M


def _masked_cell_l2(p: torch.Tensor, t: torch.Tensor, M: torch.Tensor, normalize: bool) -> torch.Tensor:
    if normalize:
        p, t = F.normalize(p, dim=1), F.normalize(t, dim=1)
    cell = ((p - t) ** 2).sum(1, keepdim=True)
    return (cell * M).sum() / M.sum().clamp(min=1.0)


def render_image_loss(pred: dict, batch: dict, conf: dict, teacher=None) -> dict:
    """RenderImageNet's loss (see the module docstring) and metrics (scalars) on a batch.

    pred: ``image`` (B, 3, H, W) the synthesised image; batch: :func:`make_batch`'s (``target_image``,
    ``target_dense``, ``image``, ``image_mask``, ``feature_mask``); teacher: the (frozen) local teacher, with a
    ``dense_forward`` (XFeat), needed when ``feature_weight`` > 0 (else the feature terms are not computed).
    Returns total = image_weight * image + feature_weight * feature, image (L1 over all pixels), feature (masked
    L2 of the teacher's maps, as :func:`distillation_loss`'s local term), and the metrics image_valid (L1 over
    the valid pixels of I_p), ip_image, ip_image_valid, ip_feature (the same of I_p itself; no gradient).
    conf: the ``loss`` section.
    """
    conf = {**default_conf["loss"], **(conf or {})}
    S, target = pred["image"].float(), batch["target_image"].float()
    if S.shape != target.shape:
        raise ValueError(f"synthesised image {tuple(S.shape)} and target image {tuple(target.shape)} differ")
    Ip, Vm = batch["image"].float(), batch["image_mask"].float()
    nv = (Vm.sum() * 3).clamp(min=1.0)
    err = (S - target).abs()
    out = {"image": err.mean(), "image_valid": (err * Vm).sum() / nv}
    with torch.no_grad():
        ip_err = (Ip - target).abs()
        out.update(ip_image=ip_err.mean(), ip_image_valid=(ip_err * Vm).sum() / nv)
    total = float(conf["image_weight"]) * out["image"]
    fw = float(conf["feature_weight"])
    if fw > 0:
        if teacher is None or not hasattr(teacher, "dense_forward"):
            raise ValueError("render_image_loss: feature_weight > 0 needs the local teacher (with dense_forward)")
        M = _local_mask(batch, conf)
        t = batch["target_dense"].float()
        dense = teacher.dense_forward(S)[0].float()
        if dense.shape != t.shape:
            raise ValueError(f"teacher map of the synthesised image {tuple(dense.shape)} and of the target "
                             f"{tuple(t.shape)} differ")
        out["feature"] = _masked_cell_l2(dense, t, M, conf["normalize_local"])
        with torch.no_grad():
            out["ip_feature"] = _masked_cell_l2(teacher.dense_forward(Ip)[0].float(), t, M, conf["normalize_local"])
        total = total + fw * out["feature"]
    return {"total": total, **out}


def forward_losses(model, batch: dict, conf: dict, use_amp: bool, render_image_teacher=None,
                   amp_dtype: torch.dtype = torch.float16) -> dict:
    """The model's losses on a batch (:func:`distillation_loss`, or :func:`render_image_loss` when
    ``render_image_teacher`` is given), the forward under ``torch.autocast`` (``amp_dtype``) when ``use_amp``."""
    device_type = next(model.parameters()).device.type
    with torch.autocast(device_type, dtype=amp_dtype, enabled=use_amp):
        pred = model(batch)
        if render_image_teacher is not None:  # the teacher runs on the synthesised image: inside autocast too
            return render_image_loss(pred, batch, conf["loss"], render_image_teacher)
    return distillation_loss(pred, batch, conf["loss"])


def train_step(model, opt, scaler, batch: dict, conf: dict, use_amp: bool, render_image_teacher=None,
               amp_dtype: torch.dtype = torch.float16) -> dict:
    """One optimisation step of :func:`train_stage` (also what bench/bench_train.py times): the losses
    (:func:`forward_losses`), the GradScaler-scaled backward, gradient clipping (``train.grad_clip``), the step."""
    losses = forward_losses(model, batch, conf, use_amp, render_image_teacher, amp_dtype)
    opt.zero_grad(set_to_none=True)
    scaler.scale(losses["total"]).backward()
    if conf["train"]["grad_clip"]:
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(_trainable(model), float(conf["train"]["grad_clip"]))
    scaler.step(opt)
    scaler.update()
    return losses


def _architecture(conf: dict) -> str:
    arch = (conf.get("model") or {}).get("architecture", "rendernet")
    if arch not in ("rendernet", "render_image"):
        raise ValueError(f"train: model.architecture must be 'rendernet' or 'render_image', not {arch!r}")
    return arch


def _checkpoint_architecture(ckpt: dict) -> str:
    return (ckpt.get("model_conf") or {}).get("architecture") or "rendernet"


def build_render_image_model(conf: dict, descriptor_dim: int):
    """RenderImageNet from the ``model`` conf (its own keys), for teacher maps of ``descriptor_dim`` channels."""
    return RenderImageNet({**conf["model"], "architecture": "render_image", "descriptor_dim": descriptor_dim})


def _trainable(model) -> list:
    if hasattr(model, "trainable_parameters"):
        return model.trainable_parameters()
    return [p for p in model.parameters() if p.requires_grad]


# ---------------------------------------------------------------------------------------------
# Stages: frames, splits, the global teacher, the model


def _scannet_frames(conf: dict):
    d = conf["data"]
    root = Path(d["scannet_dir"])
    if not root.exists() and d.get("synthetic"):
        from .datasets import synthetic
        syn = dict(d["synthetic"])
        logger.info("Generating the synthetic dataset (%s) for %s.", syn, root)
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


def _stage_conf(conf: dict, stage: str) -> dict:
    """data / train settings of a stage (fine-tuning overrides)."""
    d, t = conf["data"], conf["train"]
    s = {"image_size": d["image_size"], "num_sources": d["num_sources"], "frame_window": d["frame_window"],
         "max_distance": d["max_distance"], "min_cos": d["min_cos"], "neighbour_pool": d["neighbour_pool"],
         "epochs": t["epochs"], "pairs_per_epoch": t["pairs_per_epoch"], "batch_size": t["batch_size"],
         "lr": t["lr"]}
    if stage == "finetune":
        f = conf["finetune"]
        s.update(frame_window=None, max_distance=f["max_distance"], min_cos=f["min_cos"],
                 neighbour_pool=f["neighbour_pool"], epochs=f["epochs"], pairs_per_epoch=f["pairs_per_epoch"])
        for k in ("image_size", "num_sources", "batch_size", "lr"):
            if f[k] is not None:
                s[k] = f[k]
    return s


def _global_model(conf: dict, stage: str, stage_dir: Path, frames: FrameSet, fit_idx: np.ndarray,
                  seed: int, resumed: bool = False) -> GlobalModel:
    gconf = dict(conf["teachers"]["global"])
    model_path, fit_max = gconf.pop("model_path", None), gconf.pop("fit_max_frames", 2000)
    if stage == "finetune" and conf["finetune"]["global_model_path"]:
        model_path = conf["finetune"]["global_model_path"]
    saved = stage_dir / GLOBAL_TEACHER
    if model_path is None and resumed and saved.exists():  # resuming: the targets must not change
        model_path = saved
    if model_path is not None:
        gm = GlobalModel.load(Path(model_path))
        if gm.kind != gconf["name"]:
            raise ValueError(f"global teacher {model_path} is a {gm.kind!r} model, the conf names {gconf['name']!r}")
        logger.info("Global teacher %s loaded from %s (%d dims).", gm.kind, model_path, gm.dim)
    else:
        gm = GlobalModel(gconf)
        idx = np.asarray(fit_idx)
        if fit_max and len(idx) > int(fit_max):
            idx = np.sort(np.random.default_rng([seed, 7]).choice(idx, int(fit_max), replace=False))
        inputs = [frames.record(i)["_input"] for i in tqdm(  # fills the frame cache on the way
            idx, desc=f"global teacher ({gm.kind})", disable=not conf["train"]["progress"], leave=False)]
        gm.fitted_on = f"{stage}-" + names_tag([frames.views[i].name for i in idx])
        gm.fit(inputs)
        logger.info("Global teacher %s fitted on %d %s frames (%d dims).", gm.kind, len(idx), stage, gm.dim)
    if not saved.exists() or Path(model_path or "") != saved:
        gm.save(saved)
    frames.set_global_model(gm)
    return gm


def build_model(conf: dict, local_teacher, gm: GlobalModel, descriptor_dim: int) -> RenderNet:
    mconf = dict(conf["model"])
    mconf.pop("architecture", None)  # 'rendernet' (RenderNet's conf has no such key)
    mconf["descriptor_dim"] = descriptor_dim
    mconf["global_dim"] = gm.dim
    if gm.kind == "gem" and "global_head_dim" not in conf["model"]:
        mconf["global_head_dim"] = gm.projection.shape[1]  # the teacher's shape: the whitening fits the FC
    model = RenderNet(mconf)
    return model


def init_heads(conf: dict, model: RenderNet, local_teacher, gm: GlobalModel, local_only: bool = False):
    if not conf["init_heads"]:
        return
    local = xfeat_descriptor_head(local_teacher) if conf["teachers"]["local"]["name"] == "xfeat" else None
    glob = None
    if not local_only and gm.kind == "gem" and model.conf["global_head_dim"] == gm.projection.shape[1] \
            and not model.conf["residual_global"]:
        glob = whitening_head(gm)
    model.init_heads_from_teacher(local, glob, freeze=conf["freeze_heads"])


def _teacher_names(conf: dict) -> dict:
    return {"local": conf["teachers"]["local"]["name"], "global": conf["teachers"]["global"]["name"]}


def _device(conf: dict) -> torch.device:
    d = conf["train"]["device"]
    if d == "auto":
        d = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(d)


def _write_log(path: Path, log: dict):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(log, indent=1))
    tmp.replace(path)
    if log.get("epochs"):
        plot_losses(log["epochs"], path.with_name(LOSS_PLOT), f"{log.get('stage', '')}: losses per epoch")


# the curves of plot_losses: (log key, BGR colour, dashed)
LOSS_CURVES = (("train_total", (40, 40, 40), False), ("val_total", (40, 40, 40), True),
               ("train_global", (180, 90, 20), False), ("val_global", (180, 90, 20), True),
               ("train_local", (30, 30, 200), False), ("val_local", (30, 30, 200), True))


def plot_losses(epochs: list[dict], path: Path, title: str = "losses per epoch", size=(720, 420)) -> Path:
    """A PNG (W, H = size) of the train and validation losses (total, global, local) over the epochs of a stage's
    log (its ``epochs`` entries); curves absent from the log are left out. Written atomically; returns path."""
    W, H = size
    left, right, top, bottom = 70, 170, 36, 40
    img = np.full((H, W, 3), 255, np.uint8)
    curves = [(k, c, d, np.array([e.get(k, np.nan) for e in epochs], np.float64)) for k, c, d in LOSS_CURVES]
    curves = [cv for cv in curves if np.isfinite(cv[3]).any()]
    vals = np.concatenate([v[np.isfinite(v)] for *_, v in curves]) if curves else np.zeros(1)
    lo, hi = float(vals.min()), float(vals.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    n = len(epochs)
    x_of = lambda i: int(round(left + (i + 0.5) * (W - left - right) / n))  # noqa: E731
    y_of = lambda v: int(round(top + (hi - v) * (H - top - bottom) / (hi - lo)))  # noqa: E731
    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (200, 200, 200)
    cv2.rectangle(img, (left, top), (W - right, H - bottom), black, 1)
    for t in np.linspace(lo + pad, hi - pad, 5):
        y = y_of(t)
        cv2.line(img, (left, y), (W - right, y), grey, 1)
        cv2.putText(img, f"{t:.3f}", (4, y + 4), font, 0.4, black, 1, cv2.LINE_AA)
    for i in range(0, n, max(1, n // 10)):
        cv2.putText(img, str(int(epochs[i].get("epoch", i)) + 1), (x_of(i) - 4, H - bottom + 16), font, 0.4, black, 1,
                    cv2.LINE_AA)
    cv2.putText(img, "epoch", ((left + W - right) // 2 - 20, H - 8), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, title, (left, 22), font, 0.55, black, 1, cv2.LINE_AA)
    for j, (key, colour, dashed, v) in enumerate(curves):
        pts = [(x_of(i), y_of(x)) for i, x in enumerate(v) if np.isfinite(x)]
        for a, b in zip(pts, pts[1:]):
            if dashed:  # every other tenth of the segment
                for t in range(0, 10, 2):
                    p0 = (int(a[0] + (b[0] - a[0]) * t / 10), int(a[1] + (b[1] - a[1]) * t / 10))
                    p1 = (int(a[0] + (b[0] - a[0]) * (t + 1) / 10), int(a[1] + (b[1] - a[1]) * (t + 1) / 10))
                    cv2.line(img, p0, p1, colour, 2, cv2.LINE_AA)
            else:
                cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for pt in pts:
            cv2.circle(img, pt, 3, colour, -1, cv2.LINE_AA)
        y = top + 14 + 20 * j
        for x0 in ((W - right + 12, W - right + 20, W - right + 28) if dashed else (W - right + 12,)):
            cv2.line(img, (x0, y - 4), (x0 + (6 if dashed else 24), y - 4), colour, 2, cv2.LINE_AA)
        cv2.putText(img, key, (W - right + 42, y), font, 0.42, black, 1, cv2.LINE_AA)
    ok, data = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"could not encode the loss plot {path}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data.tobytes())
    tmp.replace(path)
    return path


def _mean(sums: dict) -> dict:
    n = max(sums.get("n", 0), 1)
    return {k: v / n for k, v in sums.items() if k != "n"}


# ---------------------------------------------------------------------------------------------
# Training


def train_stage(stage: str, conf: dict, stage_dir: Path, local_teacher, device: torch.device, resume: bool,
                init: Optional[Path] = None) -> Path:
    """Run (or resume) one stage; returns its checkpoint_last.pt."""
    stage_dir = Path(stage_dir)
    stage_dir.mkdir(parents=True, exist_ok=True)
    seed = int(conf["seed"])
    sid = STAGES[stage]
    sc = _stage_conf(conf, stage)
    names = _teacher_names(conf)
    ckpt_path = stage_dir / CHECKPOINT
    state = None
    if resume and ckpt_path.exists():
        state = _check_resume(stage, conf, ckpt_path)
        logger.info("Resuming %s from %s (step %d).", stage, ckpt_path, state["step"])
    elif ckpt_path.exists():
        logger.warning("%s exists: starting the %s stage over (pass resume=True / --resume to continue).",
                       ckpt_path, stage)
    init_ckpt = None
    if state is None and init is not None:
        init_ckpt = load_checkpoint(init, names)
    arch = _architecture(conf)
    for what, ck, path in (("resume from", state, ckpt_path), ("start from", init_ckpt, init)):
        if ck is not None and _checkpoint_architecture(ck) != arch:
            raise ValueError(f"{stage}: cannot {what} {path}: it is a {_checkpoint_architecture(ck)!r} checkpoint, "
                             f"the conf trains model.architecture {arch!r}")
    seed_everything(seed + sid)

    # Frames and pairs.
    if stage == "pretrain":
        views, groups, orders, train_m, val_m, val_src = _scannet_frames(conf)
    else:
        views, groups, orders, train_m, val_m, val_src = _inloc_frames(conf, stage_dir)
    frames = FrameSet(views, groups, orders, sc["image_size"], local_teacher, device, conf["cache"]["max_frames"])
    cand = {}
    for split, tmask, smask in (("train", train_m, train_m), ("val", val_m, val_src)):
        cand[split] = {int(i): c for i in np.flatnonzero(tmask)
                       if len(c := neighbour_candidates(frames, int(i), smask, sc["frame_window"], sc["max_distance"],
                                                        sc["min_cos"], sc["neighbour_pool"]))}
    train_targets = np.asarray(sorted(cand["train"]), np.int64)
    val_targets = np.asarray(sorted(cand["val"]), np.int64)
    if len(train_targets) == 0:
        raise ValueError(f"{stage}: no training target has a neighbour within {sc['max_distance']} m "
                         f"(min_cos {sc['min_cos']}, frame_window {sc['frame_window']}) among {len(frames)} frames")
    logger.info("%s: %d frames, %d training and %d validation targets with sources.", stage, len(frames),
                len(train_targets), len(val_targets))

    # Teachers and model.
    gm = _global_model(conf, stage, stage_dir, frames, train_targets, seed, resumed=state is not None)
    names["global_fitted_on"] = gm.fitted_on
    n = frames.record(int(train_targets[0]))["dense"].shape[0]
    render_image = arch == "render_image"
    model = build_render_image_model(conf, n) if render_image else build_model(conf, local_teacher, gm, n)
    if state is not None:
        model.load_state_dict(state["model"])
        for f in state.get("frozen", []):
            model._freeze(f)
    else:
        if init_ckpt is not None:
            own = model.state_dict()
            keep = {k: v for k, v in init_ckpt["model"].items() if k in own and own[k].shape == v.shape
                    and not (k.startswith("fc.") and gm.kind == "gem" and conf["init_heads"])}
            dropped = sorted(set(init_ckpt["model"]) - set(keep))
            model.load_state_dict(keep, strict=False)
            logger.info("%s: initialised from %s%s.", stage, init, f" (re-initialised {dropped})" if dropped else "")
        if not render_image:
            init_heads(conf, model, local_teacher, gm)
    model = model.to(device).train()
    opt = torch.optim.Adam(_trainable(model), lr=float(sc["lr"]),
                           weight_decay=float(conf["train"]["weight_decay"]))
    use_amp = bool(conf["train"]["amp"]) and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)

    B = int(sc["batch_size"])
    steps_per_epoch = max(1, math.ceil(int(sc["pairs_per_epoch"]) / B))
    total = int(sc["epochs"]) * steps_per_epoch
    step, log, sums, best = 0, {"stage": stage, "epochs": []}, {"n": 0}, float("inf")
    if state is not None:
        if state.get("optimizer") is not None:
            opt.load_state_dict(state["optimizer"])
        ex = state["extra"]
        if ex.get("scaler") and use_amp:
            scaler.load_state_dict(ex["scaler"])
        step, log, sums, best = int(state["step"]), ex["log"], dict(ex["epoch_sums"]), float(ex["best_val"])
        set_rng_state(ex["rng"])
    log.update(steps_per_epoch=steps_per_epoch, total_steps=total, teachers=names,
               train_targets=len(train_targets), val_targets=len(val_targets))

    # Fixed validation pairs.
    vrng = np.random.default_rng([seed, sid, 10**6])
    vt = val_targets if len(val_targets) else train_targets[:0]
    vt = vt[vrng.permutation(len(vt))][: int(conf["train"]["val_pairs"])] if len(vt) else vt
    val_pairs = [(int(t), sample_sources(vrng, cand["val"][int(t)], sc["num_sources"])) for t in vt]

    def batch_of(epoch: int, b: int):
        order_rng = np.random.default_rng([seed, sid, epoch])
        reps = math.ceil(steps_per_epoch * B / len(train_targets))
        order = np.concatenate([order_rng.permutation(train_targets) for _ in range(reps)])
        tg = order[b * B:(b + 1) * B]
        brng = np.random.default_rng([seed, sid, epoch, b])
        return [int(t) for t in tg], [sample_sources(brng, cand["train"][int(t)], sc["num_sources"]) for t in tg]

    def forward(batch):
        return forward_losses(model, batch, conf, use_amp, local_teacher if render_image else None)

    @torch.no_grad()
    def validate():
        if not val_pairs:
            return None
        model.eval()
        vs = {"n": 0}
        for k in range(0, len(val_pairs), B):
            chunk = val_pairs[k:k + B]
            losses = forward(make_batch(frames, [t for t, _ in chunk], [s for _, s in chunk], conf["render"],
                                        conf["loss"]["max_keypoints"]))
            for key, v in losses.items():
                vs[key] = vs.get(key, 0.0) + float(v) * len(chunk)
            vs["n"] += len(chunk)
        model.train()
        return _mean(vs)

    def checkpoint(path=ckpt_path):
        extra = {"stage": stage, "log": log, "epoch_sums": sums, "best_val": best, "rng": rng_state(),
                 "scaler": scaler.state_dict() if use_amp else None, "total_steps": total}
        save_checkpoint(path, model, conf, names, opt, step, extra)

    stop = conf["train"]["max_steps"]
    stop = total if stop is None else min(total, int(stop))
    bar = tqdm(total=total, initial=step, desc=stage, disable=not conf["train"]["progress"], dynamic_ncols=True)
    t0 = time.time()
    while step < stop:
        epoch, b = divmod(step, steps_per_epoch)
        targets, sources = batch_of(epoch, b)
        batch = make_batch(frames, targets, sources, conf["render"], conf["loss"]["max_keypoints"])
        losses = train_step(model, opt, scaler, batch, conf, use_amp, local_teacher if render_image else None)
        step += 1
        losses = {k: float(v.detach()) for k, v in losses.items()}
        for key, v in losses.items():
            sums[key] = sums.get(key, 0.0) + v
        sums["n"] += 1
        bar.update(1)
        if render_image:
            bar.set_postfix(loss=f"{losses['total']:.4f}", l1=f"{losses['image']:.4f}",
                            **({"feat": f"{losses['feature']:.4f}"} if "feature" in losses else {}))
        else:
            bar.set_postfix(loss=f"{losses['total']:.4f}", glob=f"{losses['global']:.4f}",
                            local=f"{losses['local']:.4f}")
        if step % steps_per_epoch == 0:  # end of an epoch
            val = validate()
            entry = {"epoch": epoch, "step": step, **{f"train_{k}": v for k, v in _mean(sums).items()},
                     **({f"val_{k}": v for k, v in val.items()} if val else {}),
                     "seconds": time.time() - t0}
            log["epochs"].append(entry)
            logger.info("%s epoch %d: %s", stage, epoch,
                        ", ".join(f"{k} {v:.4f}" for k, v in entry.items() if k.startswith(("train_", "val_"))))
            sums = {"n": 0}
            if val is not None and val["total"] < best:
                best = val["total"]
                checkpoint(stage_dir / BEST)
            checkpoint()
            _write_log(stage_dir / LOG, log)
        elif step % int(conf["train"]["checkpoint_every"]) == 0 or step == stop:
            checkpoint()
    bar.close()
    if not ckpt_path.exists() or (state is not None and step == int(state["step"])):
        checkpoint()
    _write_log(stage_dir / LOG, log)
    return ckpt_path


# conf keys that do not change what the steps compute: a run may be resumed with other values of these
RESUME_FREE = (("train", "max_steps"), ("train", "num_threads"), ("train", "progress"), ("train", "checkpoint_every"),
               ("cache", "max_frames"))
RUN_CONF = "train_conf.yaml"
RUN_FILES = (CHECKPOINT, BEST, LOG, LOSS_PLOT, GLOBAL_TEACHER)  # what a stage writes into its folder


def run_record(conf: dict) -> dict:
    """The provenance record of a training run (its folder's train_conf.yaml): the conf without
    :data:`RESUME_FREE`, and the identities of the files the conf names (the init checkpoint, global models)."""
    kept = copy.deepcopy(conf)
    for section, key in RESUME_FREE:
        kept.get(section, {}).pop(key, None)
    files = {"finetune.init": conf["finetune"]["init"], "finetune.global_model_path":
             conf["finetune"]["global_model_path"], "teachers.global.model_path": conf["teachers"]["global"].get(
                 "model_path")}
    return provenance.make_record("train", kept, {k: provenance.file_identity(Path(v)) if v and Path(v).is_file()
                                                  else v for k, v in files.items()})


def _check_resume(stage: str, conf: dict, ckpt_path: Path) -> dict:
    """The checkpoint a stage resumes from, after the checks that say what is wrong most precisely (teachers,
    architecture)."""
    state = load_checkpoint(ckpt_path, _teacher_names(conf))  # a teacher mismatch raises here, before any work
    arch = _architecture(conf)
    if _checkpoint_architecture(state) != arch:
        raise ValueError(f"{stage}: cannot resume from {ckpt_path}: it is a {_checkpoint_architecture(state)!r} "
                         f"checkpoint, the conf trains model.architecture {arch!r}")
    return state


def prepare_run(conf: dict, output_dir: Path, stages: list[str], resume: bool, overwrite: bool) -> tuple[dict, bool]:
    """(the run's record, resume) for training into output_dir: an existing run of another record is refused
    (resumed: after the teacher and architecture checks of its checkpoints) unless overwrite, which deletes its
    files and starts over; a folder with checkpoints and no record of ours is refused always."""
    record = run_record(conf)
    marker = output_dir / RUN_CONF
    ours = [output_dir / s / f for s in STAGES for f in RUN_FILES if (output_dir / s / f).exists()]
    if not marker.exists() and not ours:
        return record, resume
    if not marker.exists():
        raise provenance.ProvenanceError(f"training run {output_dir} holds {ours[0].relative_to(output_dir)} but no "
                                         f"{RUN_CONF} with an hloc_rendernet provenance record: it is never "
                                         "overwritten; move it away or use another --output folder")
    old = provenance.check_owned(marker, "train", "training run conf")
    if provenance.same(old, record):
        return record, resume
    if not overwrite:
        if resume:
            for stage in stages:
                if (output_dir / stage / CHECKPOINT).exists():
                    _check_resume(stage, conf, output_dir / stage / CHECKPOINT)
        diff = provenance.first_difference({"conf": old.get("conf"), "inputs": old.get("inputs")},
                                           {"conf": record["conf"], "inputs": record["inputs"]})
        raise provenance.ProvenanceError(f"training run {output_dir} was made with another conf ({diff}): pass "
                                         "--overwrite (overwrite=True) to start it over with this one, or use "
                                         "another --output folder")
    logger.warning("Training run %s was made with another conf: deleting its checkpoints and starting over.",
                   output_dir)
    for p in ours:
        p.unlink()
    provenance.remove(marker)
    return record, False


def main(conf: dict, output_dir, resume: bool = False, finetune_dir=None, overwrite: bool = False) -> Path:
    """Pretrain (``data.scannet_dir``) and / or fine-tune (``finetune.dataset_dir`` or ``finetune_dir``).

    Returns the last stage's ``checkpoint_last.pt``. An existing run folder of another conf is refused unless
    overwrite (see "Run folders" in the module docstring).
    """
    conf = load_conf(conf)
    if finetune_dir is not None:
        conf["finetune"]["dataset_dir"] = str(finetune_dir)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    stages = [s for s, on in (("pretrain", conf["data"]["scannet_dir"]), ("finetune", conf["finetune"]["dataset_dir"]))
              if on]
    if not stages:
        raise ValueError("train: nothing to do: set data.scannet_dir (pretraining) and / or finetune.dataset_dir")
    record, resume = prepare_run(conf, output_dir, stages, resume, overwrite)
    if conf["train"]["num_threads"]:
        torch.set_num_threads(int(conf["train"]["num_threads"]))
    device = _device(conf)
    provenance.write_text(output_dir / RUN_CONF, yaml.safe_dump(conf, sort_keys=False), record)
    lconf = {**conf["teachers"]["local"], "dense": True, "normalize_dense": False}
    local_teacher = get_model(lconf["name"])(lconf).eval().to(device)
    local_teacher.requires_grad_(False)  # frozen (RenderImageNet's feature loss differentiates through it)
    last = Path(conf["finetune"]["init"]) if conf["finetune"]["init"] else None
    for stage in stages:
        init = last if stage == "finetune" else None
        last = train_stage(stage, conf, output_dir / stage, local_teacher, device, resume, init)
    return last


def _parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--conf", type=Path, required=True, help="YAML training conf (see confs/train_*.yaml)")
    p.add_argument("--output", type=Path, default=Path("outputs/train"), help="output folder")
    p.add_argument("--resume", action="store_true", help="continue from the stages' checkpoint_last.pt")
    p.add_argument("--finetune", type=Path, default=None, metavar="DATASET_DIR",
                   help="fine-tune on this InLoc-layout database (after pretraining if data.scannet_dir is set)")
    p.add_argument("--scannet", type=Path, default=None, help="override data.scannet_dir")
    p.add_argument("--no-pretrain", action="store_true", help="skip pretraining (fine-tune only)")
    p.add_argument("--overwrite", action="store_true",
                   help="start over a run folder of another conf (never one without our provenance record)")
    return p.parse_args(argv)


if __name__ == "__main__":
    args = _parse_args()
    conf = load_conf(args.conf)
    if args.scannet is not None:
        conf["data"]["scannet_dir"] = str(args.scannet)
    if args.no_pretrain:
        conf["data"]["scannet_dir"] = None
    print(main(conf, args.output, resume=args.resume, finetune_dir=args.finetune, overwrite=args.overwrite))
