"""SuperPoint as a local teacher (the paper's), and a stand-in with its interface and fixed random weights.

:class:`SuperPoint` is SuperPoint's published network (DeTone et al., 2018): a grey-scale input at the size given
(an RGB one converted with OpenCV's weights, as hloc reads ``grayscale: true``),
a VGG-like encoder (``conv1a`` ... ``conv4b``, 64 - 64 - 128 - 128 channels, 2 x 2 max-pools after the first three
pairs: a map of (H // 8, W // 8) cells), a detector head (``convPa``, ``convPb``: 65 channels, 64 pixels of a cell
+ "no keypoint") and a descriptor head (``convDa``, ``convDb``: 256 channels, the map L2-normalised per cell;
``convDb`` is the 1 x 1 layer RenderNet_L's head copies). Keypoints: softmax, the 64 pixel channels put back at
full resolution, local maxima (``nms_radius``) above ``detection_threshold``, ``remove_borders`` pixels off the
border, the ``max_keypoints`` highest, at integer pixels (hloc's convention); sparse descriptors are the map
sampled with SuperPoint's bilinear rule
(:func:`~hloc_rendernet.teachers.local_teachers.sample_superpoint_descriptors`).

Weights (``weights``): a state dict with those layer names, such as ``superpoint_v1.pth`` of the
SuperGluePretrainedNetwork package that hloc's ``superpoint`` extractor loads (hloc's ``superpoint_inloc`` conf);
None looks for that file where hloc's third-party package is installed (FileNotFoundError when it is not: this
project downloads nothing); ``"random"`` draws them from ``seed`` (He-normal). :class:`SuperPointStandIn` is the
latter: SuperPoint's interface with no training, so that the teacher path (training, virtual database,
localization, refinement) is tested offline; its descriptors are random convolutional features of the image,
distinctive enough for nearest-neighbour matching of nearby views. Keypoint selection is a max-pool NMS, not the
original's iterated suppression, so keypoints can differ from hloc's SuperPoint near clusters; the features files
come from hloc's extractor, the teacher's keypoints only pick the training targets.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import torch
import torch.nn.functional as F
from kornia.color import rgb_to_grayscale
from kornia.geometry.subpix import nms2d
from torch import nn

from ..io import load_torch_file, require_file
from .base_model import BaseModel
from .local_teachers import sample_superpoint_descriptors

DESCRIPTOR_DIM = 256
WEIGHTS_MODULE = "SuperGluePretrainedNetwork.models.superpoint"  # hloc's third-party SuperPoint
ENCODER = (("conv1a", 1, 64), ("conv1b", 64, 64), ("conv2a", 64, 64), ("conv2b", 64, 64),
           ("conv3a", 64, 128), ("conv3b", 128, 128), ("conv4a", 128, 128), ("conv4b", 128, 128))


def hloc_weights_path() -> Path:
    """superpoint_v1.pth beside hloc's third-party SuperPoint, or FileNotFoundError saying what is missing."""
    try:
        spec = importlib.util.find_spec(WEIGHTS_MODULE)
    except ModuleNotFoundError:
        spec = None
    if spec is None or not spec.origin:
        raise FileNotFoundError(f"SuperPoint's weights: {WEIGHTS_MODULE} (hloc's third-party SuperPoint) is not "
                                "installed; give the teacher conf weights: PATH to superpoint_v1.pth")
    path = Path(spec.origin).parent / "weights" / "superpoint_v1.pth"
    if not path.is_file():
        raise FileNotFoundError(f"SuperPoint's weights file not found: {path}")
    return path


class SuperPoint(BaseModel):
    """Input ``image`` (B, 1 or 3, H, W) in [0, 1] (RGB to grey with OpenCV's weights). Output ``keypoints``
    (B, N, 2), ``scores`` (B, N) descending (padding: score 0, keypoint -1), ``descriptors`` (B, 256, N) unit; with
    ``dense``, ``dense_descriptors`` (B, 256, H // 8, W // 8) unit per cell."""

    default_conf = {"max_keypoints": 1024, "detection_threshold": 0.005, "nms_radius": 4, "remove_borders": 4,
                    "dense": False, "weights": None, "seed": 0}
    required_inputs = ["image"]
    detection_noise = 2.0  # hloc's SuperPoint keypoint uncertainty

    def _init(self, conf):
        for name, i, o in ENCODER:
            setattr(self, name, nn.Conv2d(i, o, 3, padding=1))
        self.convPa, self.convPb = nn.Conv2d(128, 256, 3, padding=1), nn.Conv2d(256, 65, 1)
        self.convDa, self.convDb = nn.Conv2d(128, 256, 3, padding=1), nn.Conv2d(256, DESCRIPTOR_DIM, 1)
        if conf["weights"] == "random":
            g = torch.Generator().manual_seed(int(conf["seed"]))
            with torch.no_grad():
                for m in self.modules():
                    if isinstance(m, nn.Conv2d):
                        fan_in = m.in_channels * m.kernel_size[0] * m.kernel_size[1]
                        m.weight.copy_(torch.randn(m.weight.shape, generator=g) * math.sqrt(2.0 / fan_in))
                        m.bias.zero_()
        else:
            path = hloc_weights_path() if conf["weights"] is None else require_file(conf["weights"],
                                                                                     "SuperPoint weights file")
            self.load_state_dict(load_torch_file(path, "SuperPoint weights file"), strict=True)
        self.requires_grad_(False)

    def dense_forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None, tuple]:
        """(descriptor map (B, 256, H // 8, W // 8) unit per cell, detector logits (B, 65, H // 8, W // 8), None,
        (H, W)) of an image (B, C, H, W)."""
        if image.dim() != 4:
            raise ValueError(f"SuperPoint expects an image (B, C, H, W), got shape {tuple(image.shape)}")
        x = image.float()
        if x.shape[1] == 3:  # as hloc reads a grey-scale image (OpenCV's luma weights)
            x = rgb_to_grayscale(x)
        elif x.shape[1] != 1:
            raise ValueError(f"SuperPoint expects 1 or 3 channels, got {x.shape[1]}")
        for k, (name, _, _) in enumerate(ENCODER):
            x = F.relu(getattr(self, name)(x))
            if k in (1, 3, 5):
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


class SuperPointStandIn(SuperPoint):
    """:class:`SuperPoint` with fixed random weights drawn from ``seed`` (the offline test of the teacher path)."""

    default_conf = {**SuperPoint.default_conf, "weights": "random"}
