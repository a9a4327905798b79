"""A stand-in with SuperPoint's interface and fixed random weights, to test the local-teacher interface offline.

SuperPoint's trained weights download at run time (hloc's ``superpoint_inloc``), so they are not here. This
network has its shape where RenderNet depends on it, and nothing of its training:

- a grey-scale input at the size given (no resize), a VGG-like encoder with three 2 x 2 max-pools: a map of
  (H // 8, W // 8) cells;
- a detector head of 65 channels (64 pixels of a cell + "no keypoint"), softmax, the 64 pixel channels put back
  at full resolution; local maxima (``nms_radius``) above ``detection_threshold``, ``remove_borders`` pixels off
  the border, the ``max_keypoints`` highest; keypoints at integer pixels (hloc's convention);
- a descriptor head ``convDa`` (3 x 3) then ``convDb`` (1 x 1, 256 -> 256: the layer RenderNet_L's head copies),
  the map L2-normalised per cell (``dense_descriptors``), sparse descriptors sampled from it with SuperPoint's
  bilinear sampler (:func:`~hloc_rendernet.teachers.local_teachers.sample_superpoint_descriptors`).

Weights are drawn from ``seed`` (He-normal), so the same conf gives the same outputs anywhere. Its descriptors
are random convolutional features of the image: distinctive enough for nearest-neighbour matching of nearby
views, not a trained extractor. ``channels`` sets the encoder's width (SuperPoint's: 64 - 128).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.geometry.subpix import nms2d
from torch import nn

from .base_model import BaseModel
from .local_teachers import sample_superpoint_descriptors

DESCRIPTOR_DIM = 256


class SuperPointStandIn(BaseModel):
    """Input ``image`` (B, C, H, W) in [0, 1] (channels averaged). Output ``keypoints`` (B, N, 2), ``scores`` (B, N)
    descending (padding: score 0, keypoint -1), ``descriptors`` (B, 256, N) unit; with ``dense``,
    ``dense_descriptors`` (B, 256, H // 8, W // 8) unit per cell."""

    default_conf = {"max_keypoints": 1024, "detection_threshold": 0.005, "nms_radius": 4, "remove_borders": 4,
                    "dense": False, "channels": 32, "seed": 0}
    required_inputs = ["image"]
    detection_noise = 2.0  # hloc's SuperPoint keypoint uncertainty

    def _init(self, conf):
        c = int(conf["channels"])

        def conv(i, o, k=3):
            return nn.Conv2d(i, o, k, padding=k // 2)

        self.encoder = nn.ModuleList([conv(1, c), conv(c, c), conv(c, 2 * c), conv(2 * c, 2 * c)])
        self.convPa, self.convPb = conv(2 * c, 2 * c), conv(2 * c, 65, 1)
        self.convDa, self.convDb = conv(2 * c, DESCRIPTOR_DIM), conv(DESCRIPTOR_DIM, DESCRIPTOR_DIM, 1)
        g = torch.Generator().manual_seed(int(conf["seed"]))
        with torch.no_grad():
            for m in self.modules():
                if isinstance(m, nn.Conv2d):
                    fan_in = m.in_channels * m.kernel_size[0] * m.kernel_size[1]
                    m.weight.copy_(torch.randn(m.weight.shape, generator=g) * math.sqrt(2.0 / fan_in))
                    m.bias.zero_()
        self.requires_grad_(False)

    def dense_forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None, tuple]:
        """(descriptor map (B, 256, H // 8, W // 8) unit per cell, detector logits (B, 65, H // 8, W // 8), None,
        (H, W)) of an image (B, C, H, W)."""
        if image.dim() != 4:
            raise ValueError(f"SuperPointStandIn expects an image (B, C, H, W), got shape {tuple(image.shape)}")
        x = image.float().mean(1, keepdim=True)
        for i, layer in enumerate(self.encoder):
            x = F.relu(layer(x))
            if i < 3:
                x = F.max_pool2d(x, 2)
        logits = self.convPb(F.relu(self.convPa(x)))
        dense = F.normalize(self.convDb(F.relu(self.convDa(x))), dim=1)
        return dense, logits, None, tuple(image.shape[-2:])

    @torch.no_grad()
    def _forward(self, data):
        image = data["image"]
        B, _, H, W = image.shape
        dense, logits, _, _ = self.dense_forward(image)
        heat = F.pixel_shuffle(F.softmax(logits, 1)[:, :64], 8)  # (B, 1, 8h, 8w)
        r, border = int(self.conf["nms_radius"]), int(self.conf["remove_borders"])
        keep = nms2d(heat, (2 * r + 1, 2 * r + 1), mask_only=True) & (heat > self.conf["detection_threshold"])
        if border > 0:
            inner = torch.zeros_like(keep)
            inner[..., border:keep.shape[-2] - border, border:keep.shape[-1] - border] = True
            keep = keep & inner
        scores_map = torch.where(keep, heat, torch.zeros_like(heat))[:, 0].flatten(1)  # (B, 8h * 8w)
        k = min(int(self.conf["max_keypoints"]), scores_map.shape[1])
        scores, idx = scores_map.topk(k, dim=1)
        n = int((scores > 0).sum(1).max()) if B else 0
        scores, idx = scores[:, :n], idx[:, :n]
        valid = scores > 0
        w8 = heat.shape[-1]
        keypoints = torch.stack([idx % w8, idx // w8], -1).float()
        keypoints = torch.where(valid[..., None], keypoints, keypoints.new_tensor(-1.0))
        desc = sample_superpoint_descriptors(dense, keypoints.clamp(min=0), (W, H)) * valid[:, None]
        pred = {"keypoints": keypoints, "scores": scores, "descriptors": desc}
        if self.conf["dense"]:
            pred["dense_descriptors"] = dense
        return pred
