"""Distillation training of RenderNet (section III.B of the RenderNet paper), and fine-tuning on a database.

    python -m hloc_rendernet.train --conf confs/train_cpu.yaml --output outputs/train [--resume] [--overwrite]
    python -m hloc_rendernet.train --conf confs/train_cpu.yaml --finetune datasets/demo   # + fine-tuning

A training pair is a *target* posed frame and ``num_sources`` nearby *source* frames, whose colours, world XYZ
and teacher outputs are projected into the target view, giving I_p and F_p (the frames, the sources and the
batches, the image sizes and the frame cache: :mod:`hloc_rendernet.train_data`). RenderNet is trained to give
from them what the teachers give on the real target image: the global teacher's descriptor (RenderNet_G) and
XFeat's dense map (RenderNet_L), at the map's cells (the paper's loss) or at the projected keypoints
(``loss.local_at: keypoints``): the losses of :mod:`hloc_rendernet.train_losses`, with their formulas.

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
epoch, with the projected descriptors' validation loss in the local loss's terms where there is one, rewritten
with the log: :mod:`hloc_rendernet.train_plot`) and ``global-teacher.npz``.

Global teacher. ``teachers.global`` names a :class:`~hloc_rendernet.teachers.global_descriptors.GlobalModel`
(``gem`` by default: GeM over XFeat's dense map + PCA whitening; ``vlad`` also works). It is loaded from
``teachers.global.model_path`` when given, else fitted on (at most ``fit_max_frames`` of) the stage's training
targets and saved to the stage folder; resuming reloads that file, so the targets do not change. For
fine-tuning, ``finetune.global_model_path`` should be the database's own model (what ``extract_global`` wrote):
RenderNet_G must produce descriptors in the space the real database descriptors live in; without it one is
fitted on the fine-tuning cutouts; ``"pretrain"`` keeps the pretraining stage's teacher, a generic one fitted on
the training sequences and not on the database (``extract_global --fixed_model`` then describes the database with
it, so that real and virtual views share that teacher). With ``gem``, RenderNet_G's head is the teacher's shape
(``global_head_dim`` = 64): its FC is initialised with the teacher's whitening and frozen (``init_heads``), so the
network learns the whitening-independent pooled feature, and the FC is simply swapped for the database's
whitening when fine-tuning. RenderNet_L's last 1 x 1 conv is XFeat's (``block_fusion[2]``), frozen too. The
teacher names in the checkpoints are ``{"local": "xfeat", "global": "gem", "global_fitted_on": tag}``; a checkpoint
whose ``local`` / ``global`` teacher differs from the conf's raises a ValueError when resumed or fine-tuned from.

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

Teacher cache. With ``cache.teacher: true`` (off by default) each stage keeps its frames' teacher outputs (and
resized images and XYZ) on disk, computed once:
in the stage folder's ``teacher-cache/`` (``cache.dir``: in ``DIR/{stage}-{hash}/``, shared by the runs of the same
frames and teacher), checked against its own record when the stage starts (:mod:`hloc_rendernet.teacher_cache`);
a resumed or rerun stage, or another run sharing it, loads them instead of running the teacher. It is kept when a
run starts over (what it holds does not depend on the training conf) and the steps are bit-identical with or
without it (``cache.teacher: false``, the default: computed in memory each run).

Devices. CUDA when available (``train.device: auto``), with mixed precision (``torch.autocast`` float16 +
``GradScaler``) when ``train.amp``; CPU otherwise (float32). Rendering runs on the same device.

RenderImageNet (``model: {architecture: render_image}``, confs/train_render_image_cpu.yaml). The same script,
pairs, batches, stages, checkpoints, resume and fine-tuning train the paper's ablation baseline
:class:`~hloc_rendernet.render_image_net.RenderImageNet` instead (the other ``model`` keys are its conf: channels,
levels, ...): from the same input (I_p, F_p and their masks) it synthesises the image, on which the local teacher
then runs (build_virtual_db's ``render_image`` mode), trained with its own loss
(:func:`~hloc_rendernet.train_losses.render_image_loss`). The global teacher is still fitted (or loaded) and
named in the checkpoints' ``teachers`` exactly as for RenderNet, since build_virtual_db checks them against the
database's files. A checkpoint of the other architecture given to resume or ``finetune.init`` raises a
ValueError.

Python API: ``main(conf, output_dir, resume=False, finetune_dir=None) -> Path`` (the last stage's
``checkpoint_last.pt``), :func:`load_conf`, :func:`train_step`; the losses
(:func:`~hloc_rendernet.train_losses.distillation_loss`, :func:`~hloc_rendernet.train_losses.render_image_loss`)
and the data (:class:`~hloc_rendernet.train_data.FrameSet`, :func:`~hloc_rendernet.train_data.make_batch`) in
their modules.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import random
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import yaml
from tqdm import tqdm

from . import logger, provenance, teacher_cache
from .conf import merge_conf
from .extract_global import names_tag
from .render_image_net import RenderImageNet
from .rendernet import RenderNet, load_checkpoint, save_checkpoint, whitening_head
from .render import default_conf as render_defaults
from .teachers.local_teachers import descriptor_head, find_local_teacher
from .teachers import get_model
from .teachers.global_descriptors import GlobalModel
from .train_data import FrameSet, _inloc_frames, _scannet_frames, make_batch, neighbour_candidates, sample_sources
from .train_losses import default_conf as default_loss_conf, forward_losses
from .train_plot import plot_losses

CHECKPOINT = "checkpoint_last.pt"
BEST = "checkpoint_best.pt"
LOG = "train_log.json"
LOSS_PLOT = "train_losses.png"  # beside the log: its losses per epoch (plot_losses)
GLOBAL_TEACHER = "global-teacher.npz"
PRETRAIN_TEACHER = "pretrain"  # finetune.global_model_path: keep the pretraining stage's global teacher
TEACHER_CACHE = "teacher-cache"  # the stage's teacher cache folder (cache.dir None); kept when a run starts over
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
    "loss": default_loss_conf,      # the losses' conf (train_losses.default_conf)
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
    "cache": {
        "max_frames": 256,          # frame records kept in memory (least recently used evicted)
        "teacher": False,           # keep each frame's teacher outputs on disk (teacher_cache): computed once;
                                    #   off by default: it pays where the LRU evicts frames or runs repeat
        "dir": None,                # where: None: the stage folder's teacher-cache/; else DIR/{stage}-{its record's
                                    #   hash}/, so that runs of the same frames and teacher share it
    },
    "finetune": {
        "dataset_dir": None,        # InLoc-layout dataset root; None: no fine-tuning
        "init": None,               # checkpoint to start from (None: this run's pretraining, else from scratch)
        "global_model_path": None,  # the database's global model (.npz of extract_global); None: fit one on the
                                    #   cutouts; "pretrain": the pretraining stage's teacher (a generic one, fitted
                                    #   on the sequences: extract_global --fixed_model it for the database)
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
# One optimisation step


def train_step(model, opt, scaler, batch: dict, conf: dict, use_amp: bool, render_image_teacher=None,
               amp_dtype: torch.dtype = torch.float16) -> dict:
    """One optimisation step of :func:`train_stage` (also what bench/bench_train.py times): the losses
    (:func:`~hloc_rendernet.train_losses.forward_losses`), the GradScaler-scaled backward, gradient clipping
    (``train.grad_clip``), the step."""
    losses = forward_losses(model, batch, conf, use_amp, render_image_teacher, amp_dtype)
    opt.zero_grad(set_to_none=True)
    scaler.scale(losses["total"]).backward()
    if conf["train"]["grad_clip"]:
        scaler.unscale_(opt)
        torch.nn.utils.clip_grad_norm_(_trainable(model), float(conf["train"]["grad_clip"]))
    scaler.step(opt)
    scaler.update()
    return losses


def _trainable(model) -> list:
    if hasattr(model, "trainable_parameters"):
        return model.trainable_parameters()
    return [p for p in model.parameters() if p.requires_grad]


# ---------------------------------------------------------------------------------------------
# Stages: the global teacher, the model, the log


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
    if stage == "finetune" and conf["finetune"]["global_model_path"] == PRETRAIN_TEACHER:
        model_path = stage_dir.parent / "pretrain" / GLOBAL_TEACHER  # this run's pretraining teacher, kept
        if not model_path.is_file():
            raise FileNotFoundError(f"finetune.global_model_path {PRETRAIN_TEACHER!r}: this run has no pretraining "
                                    f"teacher {model_path} (pretrain first, with data.scannet_dir set)")
    elif stage == "finetune" and conf["finetune"]["global_model_path"]:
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
    spec = find_local_teacher(conf["teachers"]["local"]["name"])
    if spec is not None:  # RenderNet samples its map as the teacher samples its own
        model.sampler = spec.sampler
    return model


def with_teacher_grid(conf: dict) -> dict:
    """conf with the render's ``feature_grid`` of the local teacher's map (teachers/local_teachers.py) where its
    ``render`` section sets none; XFeat's is the render's default, so an XFeat conf (and its run record) is
    unchanged."""
    spec = find_local_teacher(conf["teachers"]["local"]["name"])
    if spec is not None and "feature_grid" not in conf["render"] and spec.grid != render_defaults["feature_grid"]:
        conf = {**conf, "render": {**conf["render"], "feature_grid": spec.grid}}
    return conf


def init_heads(conf: dict, model: RenderNet, local_teacher, gm: GlobalModel, local_only: bool = False):
    if not conf["init_heads"]:
        return
    spec = find_local_teacher(conf["teachers"]["local"]["name"])
    local = descriptor_head(local_teacher, spec) if spec is not None else None
    glob = None
    if not local_only and gm.kind == "gem" and model.conf["global_head_dim"] == gm.projection.shape[1] \
            and not model.conf["residual_global"]:
        glob = whitening_head(gm)
    model.init_heads_from_teacher(local, glob, freeze=conf["freeze_heads"])


def _teacher_names(conf: dict) -> dict:
    """The teachers a checkpoint records: the local one by its spec's name where it has one ('aliked' is
    'aliked-n16'), else as the conf names it."""
    local = conf["teachers"]["local"]["name"]
    spec = find_local_teacher(local)
    return {"local": spec.name if spec is not None else local, "global": conf["teachers"]["global"]["name"]}


def _device(conf: dict) -> torch.device:
    d = conf["train"]["device"]
    if d == "auto":
        d = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(d)


def local_reference(loss_conf: dict) -> Optional[str]:
    """The log key of the projected descriptors' loss in the local loss's own terms (RenderNet_L unchanged), or
    None where there is none (the cell loss)."""
    if loss_conf["local_at"] != "keypoints":
        return None
    return "local_projected_contrastive" if loss_conf["keypoint_loss"] == "contrastive" else "local_projected"


def _write_log(path: Path, log: dict, reference: Optional[str] = None):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(log, indent=1))
    tmp.replace(path)
    if log.get("epochs"):
        plot_losses(log["epochs"], path.with_name(LOSS_PLOT), f"{log.get('stage', '')}: losses per epoch",
                    reference=f"val_{reference}" if reference else None)


def _mean(sums: dict) -> dict:
    n = max(sums.get("n", 0), 1)
    return {k: v / n for k, v in sums.items() if k != "n"}


# ---------------------------------------------------------------------------------------------
# Training


def _stage_start(stage: str, conf: dict, ckpt_path: Path, resume: bool, init: Optional[Path],
                 names: dict) -> tuple[Optional[dict], Optional[dict], str]:
    """(the checkpoint the stage resumes from or None, the checkpoint ``init`` it starts from or None, the conf's
    model architecture), after the checks of their teachers and architectures."""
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
    return state, init_ckpt, arch


def stage_teacher_cache(stage: str, conf: dict, stage_dir: Path, sc: dict, local_teacher, device: torch.device,
                        overwrite: bool = False) -> Optional[teacher_cache.TeacherCache]:
    """The stage's teacher cache (None if ``cache.teacher`` is off) of the local teacher's outputs on the stage's
    frames (sc: its :func:`_stage_conf`): the stage folder's :data:`TEACHER_CACHE`, or with ``cache.dir`` the
    folder ``{stage}-{12 hex digits}`` there, named by the hash of the cache's record, so that the runs that share
    cache.dir share the caches of the same frames and teacher, and never meet another's. A cache folder holding
    another record is refused unless overwrite (:mod:`hloc_rendernet.teacher_cache`)."""
    c = conf["cache"]
    if not c["teacher"]:
        return None
    root = conf["data"]["scannet_dir"] if stage == "pretrain" else conf["finetune"]["dataset_dir"]
    record = teacher_cache.record(local_teacher, sc["image_size"], device, root)
    folder = Path(stage_dir) / TEACHER_CACHE
    if c["dir"]:
        folder = Path(c["dir"]) / f"{stage}-{teacher_cache.record_key(record)}"
    return teacher_cache.TeacherCache(folder, record, device, overwrite)


def _stage_pairs(stage: str, conf: dict, stage_dir: Path, sc: dict, local_teacher, device: torch.device,
                 overwrite: bool = False):
    """(frames, source candidates {"train" | "val": {target: candidates}}, training targets, validation targets)
    of a stage (sc: its :func:`_stage_conf`): the targets are the frames of each split with a neighbour. The
    frames read and fill the stage's teacher cache (:func:`stage_teacher_cache`): close them at the end."""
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
    frames.disk = stage_teacher_cache(stage, conf, stage_dir, sc, local_teacher, device, overwrite)
    return frames, cand, train_targets, val_targets


def _stage_model(stage: str, conf: dict, descriptor_dim: int, local_teacher, gm: GlobalModel, state: Optional[dict],
                 init_ckpt: Optional[dict], init: Optional[Path], render_image: bool):
    """The stage's model (RenderImageNet if render_image, else RenderNet): the resumed checkpoint's (state), else
    initialised from init_ckpt (the checkpoint ``init``) where given, then the teachers' heads (:func:`init_heads`)."""
    if render_image:
        model = build_render_image_model(conf, descriptor_dim)
    else:
        model = build_model(conf, local_teacher, gm, descriptor_dim)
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
    return model


def batch_pairs(seed: int, sid: int, epoch: int, b: int, B: int, steps_per_epoch: int, train_targets: np.ndarray,
                candidates: dict, num_sources: int) -> tuple[list[int], list[list[int]]]:
    """(targets, sources of each) of batch b of an epoch of stage sid: the epoch's order of the training targets
    (a seeded permutation, repeated to fill the epoch's steps_per_epoch batches of B), the sources drawn by a
    generator of (seed, sid, epoch, b) alone, so that a batch does not depend on what ran before it."""
    order_rng = np.random.default_rng([seed, sid, epoch])
    reps = math.ceil(steps_per_epoch * B / len(train_targets))
    order = np.concatenate([order_rng.permutation(train_targets) for _ in range(reps)])
    tg = order[b * B:(b + 1) * B]
    brng = np.random.default_rng([seed, sid, epoch, b])
    return [int(t) for t in tg], [sample_sources(brng, candidates[int(t)], num_sources) for t in tg]


def train_stage(stage: str, conf: dict, stage_dir: Path, local_teacher, device: torch.device, resume: bool,
                init: Optional[Path] = None, overwrite: bool = False) -> Path:
    """Run (or resume) one stage; returns its checkpoint_last.pt. overwrite: a teacher cache of another record is
    replaced (else refused)."""
    stage_dir = Path(stage_dir)
    stage_dir.mkdir(parents=True, exist_ok=True)
    seed = int(conf["seed"])
    sid = STAGES[stage]
    sc = _stage_conf(conf, stage)
    names = _teacher_names(conf)
    ckpt_path = stage_dir / CHECKPOINT
    state, init_ckpt, arch = _stage_start(stage, conf, ckpt_path, resume, init, names)
    seed_everything(seed + sid)

    # Frames and pairs.
    frames, cand, train_targets, val_targets = _stage_pairs(stage, conf, stage_dir, sc, local_teacher, device,
                                                            overwrite)

    try:
        # Teachers and model.
        gm = _global_model(conf, stage, stage_dir, frames, train_targets, seed, resumed=state is not None)
        names["global_fitted_on"] = gm.fitted_on
        n = frames.record(int(train_targets[0]))["dense"].shape[0]
        render_image = arch == "render_image"
        reference = None if render_image else local_reference(conf["loss"])  # drawn beside val_local
        model = _stage_model(stage, conf, n, local_teacher, gm, state, init_ckpt, init, render_image)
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
            return batch_pairs(seed, sid, epoch, b, B, steps_per_epoch, train_targets, cand["train"], sc["num_sources"])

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
                _write_log(stage_dir / LOG, log, reference)
            elif step % int(conf["train"]["checkpoint_every"]) == 0 or step == stop:
                checkpoint()
        bar.close()
        if not ckpt_path.exists() or (state is not None and step == int(state["step"])):
            checkpoint()
        _write_log(stage_dir / LOG, log, reference)
        return ckpt_path
    finally:
        frames.close()  # the frames computed since the teacher cache's last write are written


# conf keys that do not change what the steps compute: a run may be resumed with other values of these
RESUME_FREE = (("train", "max_steps"), ("train", "num_threads"), ("train", "progress"), ("train", "checkpoint_every"),
               ("cache", "max_frames"), ("cache", "teacher"), ("cache", "dir"))
# keys added after run folders were recorded, at the value that trains as before: left out of the record at that
# value, so that a folder recorded before the key existed still resumes
NEUTRAL_DEFAULTS = ((("loss", "distance_weight"), 0.0),)
RUN_CONF = "train_conf.yaml"
# what a stage writes into its folder, deleted when a run starts over; and its TEACHER_CACHE folder, which is not:
# it holds the teachers' outputs, checked against its own record (teacher_cache) when a stage opens it
RUN_FILES = (CHECKPOINT, BEST, LOG, LOSS_PLOT, GLOBAL_TEACHER)


def run_record(conf: dict) -> dict:
    """The provenance record of a training run (its folder's train_conf.yaml): the conf without
    :data:`RESUME_FREE`, and the identities of the files the conf names (the init checkpoint, global models)."""
    kept = copy.deepcopy(conf)
    for section, key in RESUME_FREE:
        kept.get(section, {}).pop(key, None)
    for (section, key), neutral in NEUTRAL_DEFAULTS:
        if kept.get(section, {}).get(key) == neutral:
            kept[section].pop(key)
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
    conf = with_teacher_grid(load_conf(conf))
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
    lconf = {**conf["teachers"]["local"], "dense": True}
    spec = find_local_teacher(lconf["name"])
    if spec is not None:
        spec.check_conf(lconf)  # e.g. ALIKED's sampler holds aliked-n16's head: another model_name is refused
    teacher_class = get_model(lconf["name"])
    if "normalize_dense" in teacher_class.default_conf:  # XFeat's raw map (a stand-in's is unit per cell)
        lconf["normalize_dense"] = False
    local_teacher = teacher_class(lconf).eval().to(device)
    local_teacher.requires_grad_(False)  # frozen (RenderImageNet's feature loss differentiates through it)
    last = Path(conf["finetune"]["init"]) if conf["finetune"]["init"] else None
    for stage in stages:
        init = last if stage == "finetune" else None
        last = train_stage(stage, conf, output_dir / stage, local_teacher, device, resume, init, overwrite)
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
