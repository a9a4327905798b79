"""The losses of distillation training (:mod:`hloc_rendernet.train`): RenderNet's and RenderImageNet's.

A batch (:func:`hloc_rendernet.train_data.make_batch`) holds I_p and F_p, the target's teacher outputs and the
projected keypoints. RenderNet is trained so that (:func:`distillation_loss`)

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
``loss.max_keypoints``, the highest scores), with s() the teacher's sampler (XFeat's bicubic by default:
:mod:`~hloc_rendernet.teachers.local_teachers`),

    local = mean_k || normalize(d_proj(k) + s(L)(k) - s(F_p)(k)) - s(D)(k) ||^2

where d_proj is the source's own descriptor carried to k (``loss.keypoint_form``: ``keypoint_correction``, the
default, takes L only where F_p exists, as build_virtual_db's form of that name). The cell loss trains the 1/8
map, while the database samples its change at keypoints and adds it to d_proj, a quantity the cell loss never
sees. ``loss.keypoint_loss: contrastive`` replaces the distance by a symmetric InfoNCE over the target's
keypoints (:func:`keypoint_contrastive`, ``loss.temperature``): each revised descriptor must be nearer its own
teacher descriptor than the other keypoints' ones, the decision nearest-neighbour matching makes; it then also
logs ``local_distance`` and ``local_projected_contrastive``. ``loss.distance_weight`` w > 0 adds w times the
keypoint distance to the InfoNCE (``local`` = contrastive + w * distance, and ``local_projected_contrastive`` the
same sum for d_proj): InfoNCE alone only ranks a keypoint's teacher descriptor against the *target's* other
keypoints, so the revised descriptors may drift from the teacher's as a whole, which matching against another
image's teacher descriptors (a real query) does not forgive. Every batch with projected keypoints also logs
``local_projected``, the same keypoint distance for d_proj itself (RenderNet_L unchanged): the revision helps
where ``local`` at keypoints falls below it. ``confs/train_cpu.yaml`` (the pipelines' conf) trains the
contrastive keypoint loss; :data:`default_conf` (the training conf's ``loss`` section) and
``confs/train_paper.yaml`` keep the paper's cell loss.

RenderImageNet (``model: {architecture: render_image}``, :class:`~hloc_rendernet.render_image_net.RenderImageNet`)
synthesises the image, on which the local teacher then runs; its loss (:func:`render_image_loss`) is

    loss = image_weight   * mean_{b,c,pixels} | S - I |
         + feature_weight * sum_{b,cells} M * || X(S) - D ||^2 / sum M

with ``S`` the synthesised image and ``I`` the real target image at the network size (``target_image`` of
:func:`~hloc_rendernet.train_data.make_batch`: exactly the input XFeat's dense map D was computed on), L1 over
*all* pixels (the holes of I_p too: the network has to fill them, as RenderNet_L has to synthesise descriptors
there), and ``X(S)`` XFeat's dense map of the synthesised image, compared with D exactly as RenderNet_L's map is
(per-cell L2 normalisation with ``normalize_local``, the mask M = feature_mask dilated by ``mask_dilation``). The
teacher is frozen but differentiated through. Why both: what the virtual view is used for is the teacher's
descriptors of S, and an L1 optimum is the conditional mean of the pixels (blurry where the sources disagree or
leave holes) on which XFeat's descriptors are not those of a real image; the feature term (a perceptual loss with
the very teacher) asks for what matters downstream, the L1 term keeps S an image (the feature term alone is blind
to colour and exposure, and XFeat's map is 1/8 resolution). ``loss.image_weight`` 1 and ``loss.feature_weight``
0.1 by default: the feature term steers S towards what XFeat sees in the real image without dominating, which
could make S drift away from an image towards whatever pattern gives XFeat the right map (a chosen value, not a
tuned one: docs/design.md, "RenderImageNet's loss weights"); ``feature_weight: 0`` is the pure image
reconstruction (and skips the teacher's forward and backward). There is no global loss: RenderImageNet's global
descriptor is the global teacher's on the teacher's output on S. The loss dict also holds, as metrics (no
gradient), the L1 over the valid pixels of I_p (``image_valid``) and the same L1 / feature terms of I_p itself
(``ip_image``, ``ip_image_valid``, ``ip_feature``), so the log says whether S beats I_p.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

from .rendernet import keypoint_descriptors
from .teachers.xfeat import sample_dense_descriptors

# the training conf's ``loss`` section (hloc_rendernet.train.default_conf["loss"])
default_conf = {"global_weight": 1.0, "local_weight": 1.0, "mask_dilation": 1, "normalize_local": True,
                "local_at": "cells",     # "cells": || L - D || on the map; "keypoints": at the projected keypoints,
                                         #   in build_virtual_db's keypoint form (see the module docstring)
                "max_keypoints": 1024,   # projected keypoints per target for "keypoints" (the highest scores)
                "keypoint_form": "keypoint_correction",  # for "keypoints": build_virtual_db's local_descriptors
                "keypoint_loss": "distance",  # for "keypoints": "distance" (|| d - t ||^2) or "contrastive"
                "temperature": 0.05,     # of the contrastive loss's softmax over the target's keypoints
                "distance_weight": 0.0,  # for "contrastive": + this weight x the keypoint distance (0: InfoNCE only)
                "image_weight": 1.0, "feature_weight": 0.1}  # the last two: RenderImageNet only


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


def distillation_loss(pred: dict, batch: dict, conf: dict, sampler: Callable = sample_dense_descriptors) -> dict:
    """Global, local and total distillation losses (scalars) of RenderNet's outputs on a batch.

    global: mean over the batch of || G - g ||^2 (both L2-normalised); local (``local_at: cells``): || L - D ||^2
    summed over channels, averaged over the cells of :func:`_local_mask`, L and D L2-normalised per cell first
    with ``normalize_local``; with ``local_at: keypoints`` see the module docstring. conf: the ``loss`` section;
    sampler: the local teacher's (teachers/local_teachers.py; the model's ``sampler``), XFeat's by default.
    """
    conf = {**default_conf, **(conf or {})}
    g = ((pred["global_descriptor"].float() - batch["target_global"].float()) ** 2).sum(-1).mean()
    if conf["local_at"] not in ("cells", "keypoints"):
        raise ValueError(f"loss.local_at must be 'cells' or 'keypoints', not {conf['local_at']!r}")
    if conf["keypoint_loss"] not in ("distance", "contrastive"):
        raise ValueError(f"loss.keypoint_loss must be 'distance' or 'contrastive', not {conf['keypoint_loss']!r}")
    out = {}
    has_keypoints = "kp" in batch and bool(batch["kp_valid"].any())
    if has_keypoints:
        kp, valid, size = batch["kp"], batch["kp_valid"], batch["kp_image_size"]
        target = sampler(batch["target_dense"].float(), kp, size)
        projected = F.normalize(batch["kp_descriptors"].float(), dim=1)
        out["local_projected"] = keypoint_distance(projected, target, valid)
    if conf["local_at"] == "cells":
        loc = _masked_cell_l2(pred["dense_descriptors"].float(), batch["target_dense"].float(),
                              _local_mask(batch, conf), conf["normalize_local"])
    elif has_keypoints:
        revised = keypoint_descriptors(pred["dense_descriptors"].float(), batch["features"].float(),
                                       batch["feature_mask"].float(), projected, kp, size, conf["keypoint_form"],
                                       sampler)
        if conf["keypoint_loss"] == "distance":
            loc = keypoint_distance(revised, target, valid)
        else:
            w = float(conf["distance_weight"])  # > 0 keeps the revised descriptors near the teacher's
            loc = keypoint_contrastive(revised, target, valid, conf["temperature"])
            with torch.set_grad_enabled(w > 0 and torch.is_grad_enabled()):  # a graph only where it is trained
                distance = keypoint_distance(revised, target, valid)
            with torch.no_grad():  # the reference in the loss's own terms, and the distance it trades
                reference = keypoint_contrastive(projected, target, valid, conf["temperature"])
            if w > 0:
                loc, reference = loc + w * distance, reference + w * out["local_projected"].detach()
            out["local_projected_contrastive"], out["local_distance"] = reference, distance.detach()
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

    pred: ``image`` (B, 3, H, W) the synthesised image; batch: :func:`train_data.make_batch`'s (``target_image``,
    ``target_dense``, ``image``, ``image_mask``, ``feature_mask``); teacher: the (frozen) local teacher, with a
    ``dense_forward`` (XFeat), needed when ``feature_weight`` > 0 (else the feature terms are not computed).
    Returns total = image_weight * image + feature_weight * feature, image (L1 over all pixels), feature (masked
    L2 of the teacher's maps, as :func:`distillation_loss`'s local term), and the metrics image_valid (L1 over
    the valid pixels of I_p), ip_image, ip_image_valid, ip_feature (the same of I_p itself; no gradient).
    conf: the ``loss`` section.
    """
    conf = {**default_conf, **(conf or {})}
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
    return distillation_loss(pred, batch, conf["loss"], getattr(model, "sampler", sample_dense_descriptors))
