"""RenderNet: global and local features of a virtual view from what nearby real views project into it.

The network of section III.B of the RenderNet paper, as a :class:`BaseModel`::

    I_p (B, 3, H, W) + mask (B, 1, H, W)
        -> ResNet-18 stem: conv1 (4 input channels) / bn / relu / maxpool / layer1 / layer2   (B, 128, H/8, W/8)
        -> concat [ . , F_p (B, n, H/8, W/8), feature mask (B, 1, H/8, W/8) ]                (B, 129 + n, H/8, W/8)
        |-> RenderNet_L: 2 x (conv3x3 + BN + ReLU) -> 1 x 1 head                             (B, n, H/8, W/8)
        |-> RenderNet_G: 1 x 1 adapter to 128 -> ResNet-18 layer3 (1/16) / layer4 (1/32)
                         -> [1 x 1 to ``global_head_dim``] -> GeM -> FC -> L2                 (B, m)

Design choices (documented here because the paper leaves them open):

- **Backbone.** The ResNet-18 is written out (BasicBlock) since torchvision is not available beside this torch.
  conv1 takes the colour image and its validity mask (4 channels); layer3 and layer4 are kept, not dilated, and
  run after the fusion with F_p, so the global branch sees the projected teacher features too. Module names
  follow torchvision's, so a torchvision ``resnet18`` state dict can be loaded with ``backbone_weights``
  (conv1's RGB filters are copied, the mask channel starts at zero). **No pretrained ImageNet weights are
  used by default**: downloads are forbidden on these machines, so the backbone starts from random (Kaiming)
  weights unless a local file is given. The colour image is normalised with ImageNet's mean and std (as such
  weights expect) and masked-out pixels are set to zero after that.
- **RenderNet_L** is shaped like the teacher's descriptor head: for XFeat, ``block_fusion`` is two 3 x 3
  Conv-BN-ReLU layers and a 1 x 1 convolution to 64 channels, and for SuperPoint ``convDa`` (3 x 3) and
  ``convDb`` (1 x 1 to 256). The trunk of our branch has ``local_dim`` channels (default: n) and ends with a
  1 x 1 ``head`` convolution to n, which :meth:`RenderNet.init_heads_from_teacher` can copy from the teacher
  (XFeat's ``block_fusion[2]``: a 64 -> 64 1 x 1 conv with bias; SuperPoint's ``convDb``: 256 -> 256) and
  freeze, so that the trunk learns to produce what enters the teacher's last layer. Only this last layer can be
  copied: the teacher's earlier layers see the teacher's own backbone features, which ours are not.
- **Residual L** (``residual: True``, the default):
  ``L = F_p + mask * correction(h) + (1 - mask) * head(h)``, the correction a 1 x 1 convolution initialised to
  zero. Where the feature mask is 1 the untrained network returns F_p exactly (the paper's "w/o local" variant),
  so training can only improve on it; where nothing projects (mask 0, F_p is 0 there) the head synthesises
  the descriptors; fractional masks blend the two. ``residual: False`` is the plain design ``L = head(h)``.
  L is in the space of F_p (raw or normalised teacher maps: whatever the caller projects and trains against).
- **Residual G** (``residual_global: True``, off by default): ``G = normalize(global_prior + fc_res(GeM))``
  with ``fc_res`` zero-initialised, where ``global_prior`` (B, m) is an input (e.g. the global teacher applied
  to F_p). Pooled projected features alone retrieve worse (docs/design.md, "The RenderNet model"), hence off
  by default.
- **Global head.** With ``global_head_dim: k`` the 1/32 features are reduced to k channels (1 x 1 conv),
  L2-normalised per cell, GeM-pooled (p = ``gem_p``, learnable with ``gem_learnable``) and L2-normalised before
  the FC k -> m, the shape of a GeM teacher with PCA whitening (``GlobalModel('gem')`` over XFeat: k = 64), whose
  whitening ``y = P (x - mean)`` can then be copied into the FC (``weight = P``, ``bias = -P mean``) and frozen.
  With ``global_head_dim: None`` (the default) the FC maps the 512 GeM channels directly to m (VLAD and
  learned teachers have no such linear head to copy).
- **Sizes.** H and W must be multiples of 8 and F_p must be (H/8, W/8). Inputs whose sides are not multiples of
  32 are zero-padded (bottom and right, masks 0) to the next multiple of 32 and the dense output is cropped back
  to (H/8, W/8); the global descriptor then pools over the padded 1/32 map.

Inputs (``data``):
    ``image``          (B, 3, H, W) float in [0, 1], the projected colour image I_p (zeros where nothing projects)
    ``image_mask``     (B, 1, H, W) float in [0, 1] (optional: 1 where ``image`` is non-zero in any channel)
    ``features``       (B, n, H/8, W/8) the projected teacher feature map F_p (zeros where nothing projects)
    ``feature_mask``   (B, 1, H/8, W/8) float in [0, 1] (optional: 1 where ``features`` is non-zero)
    ``keypoints``      (B, N, 2) optional, projected keypoints in pixels of the (H, W) image, hloc convention
    ``global_prior``   (B, m) optional, required with ``residual_global``
Outputs:
    ``dense_descriptors`` (B, n, H/8, W/8); ``global_descriptor`` (B, m) L2-normalised;
    ``descriptors`` (B, n, N) L2-normalised, sampled from the dense map with ``sampler`` (XFeat's
    :func:`~hloc_rendernet.teachers.xfeat.sample_dense_descriptors` by default), when ``keypoints`` are given.

Checkpoints: :func:`save_checkpoint` / :func:`load_checkpoint` / :func:`load_model` store only tensors and plain
Python values, so ``torch.load(path, weights_only=True)`` reads them; the teacher names inside are checked.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import logger
from .io import load_torch_file
from .teachers.base_model import BaseModel
from .teachers.local_teachers import XFEAT, descriptor_head, find_local_teacher
from .teachers.xfeat import sample_dense_descriptors

CHECKPOINT_FORMAT = "hloc_rendernet.rendernet"
CHECKPOINT_VERSION = 1
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ---------------------------------------------------------------------------------------------
# ResNet-18 pieces (torchvision's layout and parameter names)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3 x 3 convolutions with BN, identity (or 1 x 1 strided) shortcut."""

    expansion = 1

    def __init__(self, in_planes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or in_planes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, planes, 1, stride, bias=False),
                                            nn.BatchNorm2d(planes))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def make_layer(in_planes: int, planes: int, blocks: int = 2, stride: int = 1) -> nn.Sequential:
    """A ResNet stage of ``blocks`` BasicBlocks, the first one strided."""
    return nn.Sequential(BasicBlock(in_planes, planes, stride),
                         *[BasicBlock(planes, planes) for _ in range(blocks - 1)])


def _init_resnet(module: nn.Module):
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    for m in module.modules():  # zero-init the last BN of each block (torchvision's zero_init_residual)
        if isinstance(m, BasicBlock):
            nn.init.zeros_(m.bn2.weight)


def _conv_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class GeM(nn.Module):
    """Generalised-mean pooling (B, C, h, w) -> (B, C) of non-negative features (clamped at eps)."""

    def __init__(self, p: float = 3.0, learnable: bool = False, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)), requires_grad=learnable)
        self.eps = eps

    def forward(self, x):
        p = self.p.clamp(min=1.0)
        return x.clamp(min=self.eps).pow(p).mean((-2, -1)).pow(1.0 / p)


def _as_tensor_pair(head, name: str):
    """(weight, bias or None) from a module with .weight/.bias, a (weight, bias) pair, or a dict."""
    if isinstance(head, nn.Module):
        return head.weight.detach(), (None if getattr(head, "bias", None) is None else head.bias.detach())
    if isinstance(head, dict):
        return torch.as_tensor(head["weight"]), (None if head.get("bias") is None else torch.as_tensor(head["bias"]))
    if isinstance(head, (tuple, list)) and len(head) == 2:
        w, b = head
        return torch.as_tensor(np.asarray(w) if not torch.is_tensor(w) else w), (
            None if b is None else torch.as_tensor(np.asarray(b) if not torch.is_tensor(b) else b))
    raise TypeError(f"{name}: expected an nn.Module with weight/bias, a (weight, bias) pair or a dict, "
                    f"got {type(head).__name__}")


# ---------------------------------------------------------------------------------------------
# The model


class RenderNet(BaseModel):
    """RenderNet_G and RenderNet_L on a projected image and a projected teacher feature map.

    See the module docstring for the architecture, the conf and the input / output shapes.
    """

    default_conf = {
        "descriptor_dim": 64,      # n: the local teacher's descriptor size (XFeat 64, SuperPoint 256)
        "global_dim": 256,         # m: the global teacher's descriptor size
        "local_dim": None,         # channels of the L trunk (None: n, so the teacher's last layer fits)
        "global_head_dim": None,   # None: FC 512 -> m; k: 1x1 conv 512 -> k, cell-L2, GeM, L2, FC k -> m
        "residual": True,          # L = F_p + mask * correction + (1 - mask) * head
        "residual_global": False,  # G = normalize(global_prior + zero-initialised FC)
        "gem_p": 3.0,
        "gem_learnable": False,
        "normalize_image": True,   # ImageNet mean / std on the colour image
        "backbone_weights": None,  # local torchvision resnet18 state dict (no download: none by default)
        "weights": None,           # a RenderNet checkpoint (save_checkpoint) to load
        "expected_teachers": None, # checked against the checkpoint's teacher names when ``weights`` is set
    }
    required_inputs = ["image", "features"]

    def _init(self, conf):
        n, m = int(conf["descriptor_dim"]), int(conf["global_dim"])
        c_l = int(conf["local_dim"] or n)
        # Backbone to 1/8 (torchvision names).
        self.conv1 = nn.Conv2d(4, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = make_layer(64, 64, 2, 1)
        self.layer2 = make_layer(64, 128, 2, 2)
        fused = 128 + n + 1
        # RenderNet_L.
        self.local_trunk = nn.Sequential(_conv_bn_relu(fused, c_l), _conv_bn_relu(c_l, c_l))
        self.head = nn.Conv2d(c_l, n, 1)
        if conf["residual"]:
            self.correction = nn.Conv2d(c_l, n, 1)
            nn.init.zeros_(self.correction.weight)
            nn.init.zeros_(self.correction.bias)
        # RenderNet_G.
        self.global_adapter = _conv_bn_relu(fused, 128, 1)
        self.layer3 = make_layer(128, 256, 2, 2)
        self.layer4 = make_layer(256, 512, 2, 2)
        k = conf["global_head_dim"]
        self.global_reduce = None if k is None else nn.Conv2d(512, int(k), 1)
        self.gem = GeM(conf["gem_p"], conf["gem_learnable"])
        self.fc = nn.Linear(512 if k is None else int(k), m)
        if conf["residual_global"]:
            nn.init.zeros_(self.fc.weight)
            nn.init.zeros_(self.fc.bias)
        _init_resnet(self)
        if conf["residual"]:  # _init_resnet re-initialised every conv: zero the correction again
            nn.init.zeros_(self.correction.weight)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.sampler: Callable = sample_dense_descriptors
        self._frozen: list[str] = []
        if conf["backbone_weights"] is not None:
            self.load_backbone(conf["backbone_weights"])
        if conf["weights"] is not None:
            ckpt = load_checkpoint(conf["weights"], conf["expected_teachers"])
            self.load_state_dict(ckpt["model"])
            for name in ckpt.get("frozen", []):
                self._freeze(name)

    # -- teacher heads ---------------------------------------------------------------------------

    def _freeze(self, prefix: str):
        for name, p in self.named_parameters():
            if name == prefix or name.startswith(prefix + "."):
                p.requires_grad_(False)
        if prefix not in self._frozen:
            self._frozen.append(prefix)

    def init_heads_from_teacher(self, local_head=None, global_head=None, freeze: bool = True) -> list[str]:
        """Copy the teachers' last layers into the heads and (by default) freeze them.

        local_head: the local teacher's last 1 x 1 conv: an ``nn.Conv2d`` (XFeat: ``xfeat.net.block_fusion[2]``,
            see :func:`xfeat_descriptor_head`; SuperPoint: ``convDb``), a ``(weight, bias)`` pair or a dict, with
            weight (n, local_dim[, 1, 1]).
        global_head: the global teacher's linear head, weight (m, k) and bias (m,), e.g. the PCA whitening of a GeM
            teacher (see :func:`whitening_head`); needs ``global_head_dim: k`` (or k = 512 without it).
        Returns the names of the initialised modules. Raises ValueError when a shape does not fit.
        """
        done = []
        if local_head is not None:
            w, b = _as_tensor_pair(local_head, "local_head")
            w = w.reshape(w.shape[0], -1)
            if tuple(w.shape) != tuple(self.head.weight.shape[:2]):
                raise ValueError(f"local teacher head has weight {tuple(w.shape)}, RenderNet_L's head needs "
                                 f"{tuple(self.head.weight.shape[:2])} (descriptor_dim x local_dim)")
            with torch.no_grad():
                self.head.weight.copy_(w.reshape(self.head.weight.shape))
                self.head.bias.copy_(b if b is not None else torch.zeros_like(self.head.bias))
            done.append("head")
        if global_head is not None:
            if self.conf["residual_global"]:
                raise ValueError("residual_global: the FC is the zero-initialised correction, it cannot hold the "
                                 "teacher's head")
            w, b = _as_tensor_pair(global_head, "global_head")
            if tuple(w.shape) != tuple(self.fc.weight.shape):
                raise ValueError(f"global teacher head has weight {tuple(w.shape)}, RenderNet_G's FC needs "
                                 f"{tuple(self.fc.weight.shape)} (global_dim x global_head_dim)")
            with torch.no_grad():
                self.fc.weight.copy_(w.float())
                self.fc.bias.copy_(b.float() if b is not None else torch.zeros_like(self.fc.bias))
            done.append("fc")
        if freeze:
            for name in done:
                self._freeze(name)
        logger.info("RenderNet: heads %s initialised from the teachers%s.", done, " and frozen" if freeze else "")
        return done

    def frozen_parameters(self) -> list[nn.Parameter]:
        """Parameters frozen by :meth:`init_heads_from_teacher` (requires_grad False)."""
        return [p for name, p in self.named_parameters()
                if any(name == f or name.startswith(f + ".") for f in self._frozen)]

    def frozen_modules(self) -> list[str]:
        return list(self._frozen)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def load_backbone(self, path):
        """Load a local torchvision-style ResNet-18 state dict into conv1 / bn1 / layer1..4 (no download)."""
        state = load_torch_file(path, "backbone state dict")
        state = state.get("state_dict", state) if isinstance(state, dict) else state
        own = self.state_dict()
        loaded = []
        for k, v in state.items():
            k = k.removeprefix("module.")
            if k.split(".")[0] not in ("conv1", "bn1", "layer1", "layer2", "layer3", "layer4") or k not in own:
                continue
            if k == "conv1.weight" and v.shape[1] == 3:
                v = torch.cat([v, torch.zeros_like(v[:, :1])], 1)
            if own[k].shape != v.shape:
                raise ValueError(f"{path}: {k} has shape {tuple(v.shape)}, expected {tuple(own[k].shape)}")
            own[k] = v
            loaded.append(k)
        if not loaded:
            raise ValueError(f"{path}: no ResNet-18 backbone weights found (expected torchvision's key names)")
        self.load_state_dict(own)
        logger.info("RenderNet: loaded %d backbone tensors from %s.", len(loaded), path)

    # -- forward ---------------------------------------------------------------------------------

    def _stem(self, x: torch.Tensor) -> torch.Tensor:
        """conv1 / bn1 / relu / maxpool, (B, 4, H, W) -> (B, 64, H/4, W/4).

        In inference on the CPU the stem runs in channels-last memory format: the same values (the max-pool is
        exact, and the convolution gave bit-identical outputs here), but PyTorch's NCHW CPU max-pool kernel is
        about 10 x slower than its channels-last one at 64 x 240 x 320 and the 4-channel 7 x 7 conv is faster
        too (together about 25 ms of a 640 x 480 forward on one thread). With gradients (training) the plain
        path runs, so that the max-pool's argmax indices (its backward) stay PyTorch's NCHW ones.
        """
        if x.device.type == "cpu" and not torch.is_grad_enabled():
            x = x.contiguous(memory_format=torch.channels_last)
            return self.maxpool(self.relu(self.bn1(self.conv1(x)))).contiguous()
        return self.maxpool(self.relu(self.bn1(self.conv1(x))))

    # -- folded inference path (CPU, eval, no grad) ---------------------------------------------

    def _conv_bn_pairs(self) -> list[tuple[nn.Conv2d, nn.BatchNorm2d]]:
        """Every (convolution, the BatchNorm right after it) of the backbone and the trunks."""
        pairs = [(self.conv1, self.bn1)]
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            for blk in layer:
                pairs += [(blk.conv1, blk.bn1), (blk.conv2, blk.bn2)]
                if blk.downsample is not None:
                    pairs.append((blk.downsample[0], blk.downsample[1]))
        for seq in (*self.local_trunk, self.global_adapter):
            pairs.append((seq[0], seq[1]))
        return pairs

    def _folded(self) -> dict:
        """{conv: (weight, bias)} with each eval-mode BatchNorm folded into its convolution, channels-last.

        conv(x, w) * a + b with a = gamma / sqrt(var + eps), b = beta - mean * a (PyTorch's own eval BN) is
        conv(x, w a) + b: the same values up to float32 rounding, without the BN passes (about 15% of a CPU
        forward). Cached; the key is every source tensor's identity, storage and version counter, so that
        loading a state dict, an optimizer step, ``to(device)`` or an in-place change of a weight or a running
        statistic refreshes it. A BN's running statistics change in a training-mode forward without a version
        bump, so :meth:`train` / :meth:`eval` and every training-mode forward drop the cache. Writes through
        ``tensor.data`` bypass version counters: call :meth:`train` or :meth:`eval` after such a write.
        """
        pairs = self._conv_bn_pairs()
        key = tuple((id(t), t.data_ptr(), t._version) for c, bn in pairs
                    for t in (c.weight, bn.weight, bn.bias, bn.running_mean, bn.running_var))
        cache = getattr(self, "_folded_cache", None)
        if cache is not None and cache[0] == key:
            return cache[1]
        with torch.inference_mode(False), torch.no_grad():  # plain tensors, usable outside inference mode
            folded = {}
            for conv, bn in pairs:
                a = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                w = (conv.weight * a.view(-1, 1, 1, 1)).contiguous(memory_format=torch.channels_last)
                b = bn.bias - bn.running_mean * a
                if conv.bias is not None:
                    b = b + conv.bias * a
                folded[conv] = (w, b)
        self._folded_cache = (key, folded)
        return folded

    @staticmethod
    def _conv(conv: nn.Conv2d, x: torch.Tensor, folded: dict) -> torch.Tensor:
        w, b = folded[conv]
        return F.conv2d(x, w, b, conv.stride, conv.padding)

    def _block_folded(self, blk: BasicBlock, x: torch.Tensor, folded: dict) -> torch.Tensor:
        identity = x if blk.downsample is None else self._conv(blk.downsample[0], x, folded)
        out = self._conv(blk.conv1, x, folded).relu_()
        return self._conv(blk.conv2, out, folded).add_(identity).relu_()

    def _use_folded(self, x: torch.Tensor) -> bool:
        """The folded path runs in CPU inference: eval mode (BN uses its running statistics) without grad."""
        return x.device.type == "cpu" and not self.training and not torch.is_grad_enabled()

    def train(self, mode: bool = True):
        self._folded_cache = None  # see _folded
        return super().train(mode)

    def _trunk(self, x: torch.Tensor, fp: torch.Tensor, fm: torch.Tensor):
        """(L's trunk output (B, local_dim, Hp/8, Wp/8), the global features (B, 512, Hp/32, Wp/32)) of the
        network input x (B, 4, Hp, Wp) and F_p, its mask fp (B, n, Hp/8, Wp/8), fm (B, 1, Hp/8, Wp/8)."""
        if not self._use_folded(x):
            if self.training:
                self._folded_cache = None  # the running statistics may change (see _folded)
            y = self._stem(x)
            y = self.layer2(self.layer1(y))  # (B, 128, Hp/8, Wp/8)
            fused = torch.cat([y, fp, fm], 1)
            return self.local_trunk(fused), self.layer4(self.layer3(self.global_adapter(fused)))
        # Every convolution with its BN folded in, channels-last throughout (oneDNN's native layout on the
        # CPU: no reorder of activations per convolution), ReLU and residual sums in place.
        folded = self._folded()
        cl = torch.channels_last
        y = self._conv(self.conv1, x.contiguous(memory_format=cl), folded).relu_()
        y = self.maxpool(y)
        for layer in (self.layer1, self.layer2):
            for blk in layer:
                y = self._block_folded(blk, y, folded)
        fused = torch.cat([y, fp.contiguous(memory_format=cl), fm.contiguous(memory_format=cl)], 1)
        t = fused
        for seq in self.local_trunk:
            t = self._conv(seq[0], t, folded).relu_()
        g = self._conv(self.global_adapter[0], fused, folded).relu_()
        for layer in (self.layer3, self.layer4):
            for blk in layer:
                g = self._block_folded(blk, g, folded)
        return t, g

    def _forward(self, data):
        image, feats = data["image"].float(), data["features"].float()
        B, _, H, W = image.shape
        n = self.conf["descriptor_dim"]
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"RenderNet: image must be (B, 3, H, W), got {tuple(image.shape)}")
        if H % 8 or W % 8:
            raise ValueError(f"RenderNet: image sides must be multiples of 8, got {H} x {W} (H x W)")
        h, w = H // 8, W // 8
        if tuple(feats.shape) != (B, n, h, w):
            raise ValueError(f"RenderNet: features must be (B, n, H/8, W/8) = {(B, n, h, w)}, got "
                             f"{tuple(feats.shape)}")
        img_mask = data.get("image_mask")
        img_mask = (image.abs().sum(1, keepdim=True) > 0).float() if img_mask is None else img_mask.float()
        f_mask = data.get("feature_mask")
        f_mask = (feats.abs().sum(1, keepdim=True) > 0).float() if f_mask is None else f_mask.float()
        if tuple(img_mask.shape) != (B, 1, H, W) or tuple(f_mask.shape) != (B, 1, h, w):
            raise ValueError(f"RenderNet: masks must be (B, 1, H, W) and (B, 1, H/8, W/8), got "
                             f"{tuple(img_mask.shape)} and {tuple(f_mask.shape)}")

        x = (image - self.mean) / self.std * img_mask if self.conf["normalize_image"] else image
        Hp, Wp = math.ceil(H / 32) * 32, math.ceil(W / 32) * 32
        fp, fm = feats, f_mask
        if (Hp, Wp) != (H, W):
            pad, pad8 = (0, Wp - W, 0, Hp - H), (0, (Wp - W) // 8, 0, (Hp - H) // 8)
            x, img_mask = F.pad(x, pad), F.pad(img_mask, pad)
            fp, fm = F.pad(feats, pad8), F.pad(f_mask, pad8)

        t, g = self._trunk(torch.cat([x, img_mask], 1), fp, fm)

        # RenderNet_L.
        synth = self.head(t)
        if self.conf["residual"]:
            dense = fp + fm * self.correction(t) + (1 - fm) * synth
        else:
            dense = synth
        dense = dense[..., :h, :w].contiguous()

        # RenderNet_G: g (B, 512, Hp/32, Wp/32).
        if self.global_reduce is not None:
            g = F.normalize(F.relu(self.global_reduce(g)), dim=1)
            g = F.normalize(self.gem(g), dim=-1)
        else:
            g = self.gem(g)
        g = self.fc(g)
        if self.conf["residual_global"]:
            prior = data.get("global_prior")
            if prior is None:
                raise KeyError("RenderNet: residual_global needs the input 'global_prior' (B, m)")
            g = prior.float() + g
        pred = {"dense_descriptors": dense, "global_descriptor": F.normalize(g, dim=-1)}
        if data.get("keypoints") is not None:
            pred["descriptors"] = self.sampler(dense, data["keypoints"], (W, H))
        return pred


# ---------------------------------------------------------------------------------------------
# Teacher heads


def xfeat_descriptor_head(xfeat) -> nn.Conv2d:
    """XFeat's last descriptor layer (``block_fusion[2]``, a 64 -> 64 1 x 1 conv) from our XFeat teacher
    or a kornia ``XFeatModel`` (:func:`teachers.local_teachers.descriptor_head` of XFeat's spec)."""
    return descriptor_head(xfeat, XFEAT)


def whitening_head(global_model) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight (m, k), bias (m,)) of a fitted :class:`GlobalModel`'s PCA whitening y = P (x - mean)."""
    if not getattr(global_model, "is_fitted", False):
        raise ValueError("whitening_head: the global model is not fitted")
    P = torch.as_tensor(np.asarray(global_model.projection), dtype=torch.float32)
    mean = torch.as_tensor(np.asarray(global_model.mean), dtype=torch.float32)
    return P, -(P @ mean)


# ---------------------------------------------------------------------------------------------
# Descriptors at the projected keypoints

KEYPOINT_FORMS = ("keypoint_residual", "keypoint_correction")


def keypoint_descriptors(dense: torch.Tensor, features: torch.Tensor, feature_mask: torch.Tensor,
                         projected: torch.Tensor, keypoints: torch.Tensor, image_size,
                         form: str = "keypoint_correction", sampler: Callable = sample_dense_descriptors
                         ) -> torch.Tensor:
    """RenderNet_L's revision of the sources' own descriptors at the projected keypoints, (B, n, K) unit.

    ``normalize(projected + s(L') - s(F_p))``, s the teacher's sampler: dense L (B, n, h, w), features F_p
    (B, n, h, w), feature_mask (B, 1, h, w), projected (B, n, K) the sources' descriptors carried to keypoints
    (B, K, 2) pixels of an image of size (W, H). form ``keypoint_residual``: L' = L; ``keypoint_correction``:
    L' = m L + (1 - m) F_p, only RenderNet_L's change where F_p exists. Why the second: s reads a 4 x 4 cell
    support, so near holes s(L) - s(F_p) carries the head's synthesised cells into the source's descriptor
    (the untrained network then already moves those keypoints).
    """
    if form not in KEYPOINT_FORMS:
        raise ValueError(f"keypoint descriptor form must be one of {KEYPOINT_FORMS}, not {form!r}")
    if form == "keypoint_correction":
        dense = feature_mask * dense + (1 - feature_mask) * features
    change = sampler(dense, keypoints, image_size) - sampler(features, keypoints, image_size)
    return F.normalize(projected + change, dim=1)


# ---------------------------------------------------------------------------------------------
# Checkpoints


def network_inputs(renders: list[dict], size=None) -> dict:
    """RenderNet's batched input from render.py outputs of same-size targets.

    The feature grid (h, w) fixes the network size (8h, 8w) (the teacher's: sides rounded down
    to multiples of 32); I_p is resized to it bilinearly (as XFeat resizes a real image), its
    mask by nearest neighbour, and I_p is zeroed outside the mask. Returns ``image`` (B, 3, 8h, 8w),
    ``image_mask`` (B, 1, 8h, 8w), ``features`` (B, n, h, w), ``feature_mask`` (B, 1, h, w), and with
    ``size`` (W, H) of the target images, ``size`` as ints. Training and the virtual views (build_virtual_db,
    pose_refinement) use this one function, so that they see the same inputs.
    """
    image = torch.stack([r["image"] for r in renders]).float()
    image_mask = torch.stack([r["image_mask"] for r in renders])[:, None].float()
    features = torch.stack([r["features"] for r in renders]).float()
    feature_mask = torch.stack([r["feature_mask"] for r in renders])[:, None].float()
    h, w = features.shape[-2:]
    if image.shape[-2:] != (8 * h, 8 * w):
        image = F.interpolate(image, (8 * h, 8 * w), mode="bilinear", align_corners=False)
        image_mask = F.interpolate(image_mask, (8 * h, 8 * w), mode="nearest")
        image = image * image_mask
    out = {"image": image, "image_mask": image_mask, "features": features, "feature_mask": feature_mask}
    if size is not None:
        out["size"] = (int(size[0]), int(size[1]))
    return out


def _plain(x, where: str = "value"):
    """x with tuples as lists and numpy values as Python / torch values; TypeError on anything else."""
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, (np.bool_, np.integer, np.floating)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if torch.is_tensor(x):
        return x.detach().cpu()
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, dict):
        # int keys stay ints: an optimizer indexes its per-parameter state by int and silently
        # ignores string keys (Adam would restart on resume)
        return {(k if isinstance(k, int) else str(k)): _plain(v, f"{where}[{k!r}]") for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(x)]
    raise TypeError(f"checkpoint {where}: {type(x).__name__} cannot be stored for torch.load(weights_only=True)")


def save_checkpoint(path, model: RenderNet, conf: dict, teacher_names, optimizer=None, step: int = 0,
                    extra: Optional[dict] = None) -> Path:
    """Write a checkpoint readable with ``torch.load(path, weights_only=True)``, atomically.

    Holds: format, version, ``conf`` (the model conf, or the training conf containing it), ``teachers``
    (e.g. ``{"local": "xfeat", "global": "gem"}``), ``model`` (state dict), ``frozen`` (frozen modules),
    ``model_conf`` (the model's merged conf), ``optimizer`` (its state dict, or None), ``step`` and ``extra``.
    """
    path = Path(path)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "conf": _plain(conf, "conf"),
        "model_conf": _plain({**model.conf, "weights": None, "backbone_weights": None, "expected_teachers": None},
                             "model_conf"),
        "teachers": _plain(teacher_names, "teacher_names"),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "frozen": list(model.frozen_modules()) if hasattr(model, "frozen_modules") else [],
        "optimizer": None if optimizer is None else _plain(optimizer.state_dict(), "optimizer"),
        "step": int(step),
        "extra": _plain(extra or {}, "extra"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    torch.save(ckpt, str(tmp))
    os.replace(tmp, path)
    return path


def _teachers_match(found, expected) -> bool:
    if isinstance(expected, dict) and isinstance(found, dict):
        return all(k in found and _plain(found[k]) == _plain(v) for k, v in expected.items())
    return _plain(found) == _plain(expected)


def load_checkpoint(path, expected_teachers=None, map_location="cpu") -> dict:
    """Read a checkpoint of :func:`save_checkpoint` with ``weights_only=True``.

    expected_teachers: the teacher names the caller works with (the same structure as stored: a dict is
        compared key by key on its keys, anything else as a whole); a mismatch raises ValueError naming both.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"RenderNet checkpoint not found: {path}")
    ckpt = load_torch_file(path, "RenderNet checkpoint", map_location)  # FormatError without torch's advice
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a RenderNet checkpoint (no format {CHECKPOINT_FORMAT!r})")
    if ckpt.get("version", 0) > CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt['version']} is newer than this code "
                         f"({CHECKPOINT_VERSION})")
    if expected_teachers is not None and not _teachers_match(ckpt.get("teachers"), expected_teachers):
        raise ValueError(f"{path}: the checkpoint was trained with teachers {ckpt.get('teachers')!r}, but "
                         f"{_plain(expected_teachers)!r} are used here: its descriptors would not match")
    return ckpt


def checkpoint_teachers(ckpt: dict) -> dict:
    """A checkpoint's ``teachers`` dict ({"local": ..., "global": ..., ...}), {} when it has none."""
    teachers = ckpt.get("teachers")
    return teachers if isinstance(teachers, dict) else {}


def load_model(path, expected_teachers=None, map_location="cpu") -> tuple[RenderNet, dict]:
    """(RenderNet in eval mode with the checkpoint's weights and frozen heads, the checkpoint dict)."""
    ckpt = load_checkpoint(path, expected_teachers, map_location)
    model = RenderNet(ckpt["model_conf"])
    model.load_state_dict(ckpt["model"])
    spec = find_local_teacher(checkpoint_teachers(ckpt).get("local"))
    if spec is not None:
        model.sampler = spec.sampler  # the virtual views sample as the teacher does
    for name in ckpt.get("frozen", []):
        model._freeze(name)
    return model.eval(), ckpt
