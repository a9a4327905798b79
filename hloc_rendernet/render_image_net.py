"""RenderImageNet: the ``render_image`` ablation's network, RenderNet's input (I_p, F_p and masks) -> an image.

The ablation of the RenderNet paper that synthesises the virtual image instead of its features: the local teacher
then runs on the synthesised image (``build_virtual_db --mode render_image``). It is trained by :mod:`train`
(``model: {architecture: render_image}``, confs/train_render_image_cpu.yaml) and saved with
:func:`rendernet.save_checkpoint` (``model_conf['architecture'] == 'render_image'``); none ships with the package,
and :func:`load_render_image_net` raises a clear error for a missing checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .rendernet import load_checkpoint
from .teachers.base_model import BaseModel


class RenderImageNet(BaseModel):
    """A small image-synthesis network with RenderNet's input: I_p, F_p and masks -> an image.

    Inputs as :class:`RenderNet`: ``image`` (B, 3, H, W), ``image_mask`` (B, 1, H, W), ``features``
    (B, n, H/8, W/8), ``feature_mask`` (B, 1, H/8, W/8) (masks derived from non-zero values when absent).
    Output: ``image`` (B, 3, H, W) in [0, 1] = clamp(I_p + residual), the residual's last layer
    zero-initialised (so the untrained net returns I_p). The clamp passes gradients straight through (its value
    is the clamp, its gradient the identity), so pixels pushed out of [0, 1] are still pulled back by a loss.

    The residual is a small U-Net with ``levels`` stride-2 levels (``channels`` c at full resolution,
    min(c * 2^l, ``max_channels``) at level l, two 3 x 3 convs per level, bilinear upsampling and skip
    concatenations): F_p and its mask enter at the deepest level (resized to it when that is not 1/8), so that
    holes of I_p can be filled from context tens of pixels away. ``levels: 0`` is the plain 3-conv network (F_p
    upsampled to full resolution), a 7-pixel receptive field that cannot fill holes. H and W must be multiples
    of 2^levels (the teacher's network size: multiples of 32).
    """

    default_conf = {"architecture": "render_image", "descriptor_dim": 64, "channels": 32, "levels": 3,
                    "max_channels": 128,
                    # accepted (unused) because rendernet.save_checkpoint stores them in model_conf
                    "weights": None, "backbone_weights": None, "expected_teachers": None}
    required_inputs = ["image", "features"]

    def _init(self, conf):
        n, c, L = int(conf["descriptor_dim"]), int(conf["channels"]), int(conf["levels"])
        self.levels = L

        def block(i, o, stride=1):
            return nn.Sequential(nn.Conv2d(i, o, 3, stride=stride, padding=1), nn.ReLU(inplace=True),
                                 nn.Conv2d(o, o, 3, padding=1), nn.ReLU(inplace=True))

        if L == 0:
            self.net = nn.Sequential(nn.Conv2d(3 + 1 + n + 1, c, 3, padding=1), nn.ReLU(inplace=True),
                                     nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True),
                                     nn.Conv2d(c, 3, 3, padding=1))
            last = self.net[-1]
        else:
            ch = [min(c * 2 ** level, int(conf["max_channels"])) for level in range(L + 1)]
            self.enc = nn.ModuleList([block(3 + 1, ch[0])] + [block(ch[level - 1], ch[level], stride=2)
                                                               for level in range(1, L + 1)])
            self.fuse = block(ch[L] + n + 1, ch[L])  # the deepest level with F_p and its mask
            self.dec = nn.ModuleList([block(ch[level + 1] + ch[level], ch[level]) for level in range(L)])
            self.out = nn.Conv2d(ch[0], 3, 3, padding=1)
            last = self.out
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def _forward(self, data):
        image = data["image"].float()
        H, W = image.shape[-2:]
        im = data.get("image_mask")
        im = (image.abs().sum(1, keepdim=True) > 0).float() if im is None else im.float()
        fm = data.get("feature_mask")
        fm = (data["features"].abs().sum(1, keepdim=True) > 0).float() if fm is None else fm.float()
        feats = torch.cat([data["features"].float(), fm], 1)
        if self.levels == 0:
            x = torch.cat([image, im, F.interpolate(feats, (H, W), mode="nearest")], 1)
            residual = self.net(x)
        else:
            if H % 2 ** self.levels or W % 2 ** self.levels:
                raise ValueError(f"RenderImageNet with {self.levels} levels needs sides that are multiples of "
                                 f"{2 ** self.levels}, got {W} x {H}")
            skips, x = [], torch.cat([image, im], 1)
            for enc in self.enc:
                x = enc(x)
                skips.append(x)
            if feats.shape[-2:] != x.shape[-2:]:
                feats = F.interpolate(feats, x.shape[-2:], mode="nearest")
            x = self.fuse(torch.cat([x, feats], 1))
            for level in reversed(range(self.levels)):
                skip = skips[level]
                x = F.interpolate(x, skip.shape[-2:], mode="bilinear", align_corners=False)
                x = self.dec[level](torch.cat([x, skip], 1))
            residual = self.out(x)
        out = image + residual
        # the clamp's value exactly (out - out.detach() is 0), with the identity's gradient
        return {"image": out.clamp(0, 1).detach() + (out - out.detach())}


def load_render_image_net(path, expected_teachers=None, map_location="cpu") -> tuple[RenderImageNet, dict]:
    """A RenderImageNet from a checkpoint of :func:`rendernet.save_checkpoint`; clear errors otherwise."""
    path = Path(path) if path is not None else None
    if path is None or not path.is_file():
        raise FileNotFoundError(
            f"render_image mode needs a RenderImageNet checkpoint (an image-synthesis network trained with "
            f"RenderNet's input), and there is none at {path}: train one first (no trained RenderImageNet ships "
            f"with the package), or use the 'rendernet' or 'projected' mode.")
    ckpt = load_checkpoint(path, expected_teachers, map_location)
    mconf = ckpt.get("model_conf") or {}
    if mconf.get("architecture") != "render_image":
        raise ValueError(f"{path} is a RenderNet checkpoint, not a RenderImageNet one (model_conf['architecture'] "
                         f"= {mconf.get('architecture')!r}); render_image mode needs a RenderImageNet checkpoint")
    conf = {k: v for k, v in mconf.items() if k in RenderImageNet.default_conf}
    conf.setdefault("levels", 0)  # checkpoints from before the U-Net hold the plain 3-conv network
    net = RenderImageNet(conf)
    try:
        net.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise ValueError(f"{path}: its weights do not fit a RenderImageNet with conf {conf} ({e})") from e
    return net.eval(), ckpt
