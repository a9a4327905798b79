"""A virtual view's sources and descriptors: the real views it is rendered from, and the description of the render.

Shared by :mod:`build_virtual_db` (the virtual database) and :mod:`pose_refinement` (a view at a coarse pose), so
that both choose, load and describe a virtual view the same way; :data:`default_conf` holds the keys (and
defaults) of both.

Sources
    A source view is a database view of the virtual view's floor: image, world XYZ (the dataset's), the
    keypoints, scores and descriptors of its group in features.h5 (so the projected descriptors are the real
    database's own) and the teacher's dense map: the group's ``dense_descriptors`` when it has one (the
    ``xfeat-dense`` conf), else the file's local teacher (XFeat; ``teachers/local_teachers.py``) run on the image
    (resized to ``source_resize_max`` as extract_features does). The sources of a view are those
    :func:`render.select_sources` qualifies, re-ranked by :func:`geometry.view_distance` (centre distance +
    ``angle_weight * (1 - cos)`` of the optical axes).
    SourceViews are kept in a small LRU cache (``source_cache``), views being ordered by scan.

Descriptors
    :class:`Describer` computes the local and global descriptors of a render in each mode of
    :mod:`build_virtual_db`; :func:`rendernet_local_descriptors` is RenderNet_L's at the projected keypoints
    (``local_descriptors``).
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from . import virtual_views as vv
from .extract_features import load_image, read_image
from .geometry import view_distance
from .io import open_h5
from .render import SourceView, select_sources
from .rendernet import KEYPOINT_FORMS, keypoint_descriptors, network_inputs
from .teachers.global_descriptors import GlobalModel
from .compat import local_teacher_of, reference_group
from .teachers import get_model
from .teachers.local_teachers import local_teacher

# The keys of the sources and of RenderNet_L's descriptors: the defaults of build_virtual_db and pose_refinement
# (each adds its own keys).
default_conf = {
    "num_sources": 4,           # k nearby real views per virtual view
    "max_distance": 10.0,       # m: sources farther from the virtual centre do not qualify
    "min_cos": 0.5,             # cosine between optical axes a source needs
    "angle_weight": 2.0,        # ranking of the qualifying sources: distance + angle_weight * (1 - cos)
    "source_cache": 16,         # SourceViews kept in memory
    "source_resize_max": 1024,  # the teacher's input size for a source's dense map when features.h5 has none
    # RenderNet_L's descriptors (build_virtual_db's rendernet mode, pose_refinement's describe: rendernet):
    # 'keypoint_residual' = normalize(projected + s(L) - s(F_p)), s the teacher's sampler: RenderNet_L's change of
    # the map at the keypoint, applied to the source's own descriptor (an untrained residual RenderNet returns the
    # projected descriptors exactly);
    # 'keypoint_correction' = the same with L taken only where F_p exists (m L + (1 - m) F_p, m the feature
    # mask): s reads a 4 x 4 cell support, so at keypoints near holes s(L) - s(F_p) would carry the head's
    # synthesised cells into the source's descriptor; 'dense' = s(L), RenderNet_L's map alone (blurs the
    # sources' descriptors into cells: fewer correct matches untrained).
    "local_descriptors": "keypoint_correction",
}
LOCAL_DESCRIPTORS = KEYPOINT_FORMS + ("dense",)


def rendernet_local_descriptors(net, pred: dict, rendered: dict, keypoints: torch.Tensor, size,
                                how: str = "keypoint_correction") -> torch.Tensor:
    """RenderNet_L's descriptors (n, M) of the projected keypoints (1, M, 2) of a render; see ``local_descriptors``."""
    if how not in LOCAL_DESCRIPTORS:
        raise ValueError(f"local_descriptors must be one of {LOCAL_DESCRIPTORS}, not {how!r}")
    dense = pred["dense_descriptors"]
    if how == "dense":
        return net.sampler(dense, keypoints, size)[0]
    device = dense.device
    return keypoint_descriptors(dense, rendered["features"][None].float().to(device),
                                rendered["feature_mask"][None, None].float().to(device),
                                rendered["descriptors"][None].float().to(device), keypoints.to(device), size,
                                how, net.sampler)[0]


class SourceProvider:
    """SourceViews of database names (LRU-cached) and the candidate poses of each floor."""

    def __init__(self, dataset, features: Path, conf: dict, device, teacher: Optional[str] = None):
        """teacher: the local teacher's name (a checkpoint's ``teachers.local``); None: the features file's."""
        self.dataset, self.features, self.conf, self.device = dataset, Path(features), conf, device
        self.teacher_name = teacher
        self.cache: collections.OrderedDict[str, SourceView] = collections.OrderedDict()
        self._floors: dict = {}
        self._teacher = None

    def candidates(self, floor) -> tuple[list[str], np.ndarray]:
        """(database names, cam_from_world (M, 4, 4)) of a floor (all floors when None)."""
        if floor not in self._floors:
            names = vv.posed_names(self.dataset, [floor] if floor is not None else None)
            with open_h5(self.features, what="features file") as fd:
                names = [n for n in names if n in fd]
            poses = np.stack([np.asarray(self.dataset.cutout_pose(n)[1], np.float64) for n in names]) \
                if names else np.zeros((0, 4, 4))
            self._floors[floor] = (names, poses)
        return self._floors[floor]

    def choose(self, view: dict) -> list[str]:
        """Names of the sources of a view: those qualifying for select_sources, best by :func:`view_distance`."""
        names, poses = self.candidates(view.get("floor"))
        T = np.asarray(view["cam_from_world"], np.float64)
        c = self.conf
        idx = select_sources(T, poses, k=len(poses), max_distance=c["max_distance"], min_cos=c["min_cos"],
                             target_name=f"virtual view {view['name']}")
        R, t = poses[idx, :3, :3], poses[idx, :3, 3]
        centers = -np.einsum("nji,nj->ni", R, t)
        c_t = -T[:3, :3].T @ T[:3, 3]
        score = view_distance(centers, R[:, 2, :], c_t, T[2, :3], c["angle_weight"])
        return [names[i] for i in idx[np.argsort(score, kind="stable")][: int(c["num_sources"])]]

    def teacher(self):
        """The features file's local teacher (teachers/local_teachers.py), run for a source's dense map."""
        if self._teacher is None:
            name = self.teacher_name or local_teacher_of(
                reference_group(self.features, "features file", ("keypoints", "descriptors")))[0]
            spec = local_teacher(name or "xfeat")
            if spec.model is None:
                raise ValueError(f"features file {self.features} holds {spec.name} descriptors without their dense "
                                 f"maps, and no {spec.name} model is available here to compute them: extract the "
                                 "database with the teacher's dense maps (dense_descriptors)")
            self._teacher = get_model(spec.model)({"dense": True, "max_keypoints": 1}).eval().to(self.device)
        return self._teacher

    def get(self, name: str) -> SourceView:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        with open_h5(self.features, what="features file") as fd:
            grp = fd[name]
            feats = {k: grp[k][()] for k in ("keypoints", "scores", "descriptors", "dense_descriptors") if k in grp}
            size = tuple(int(s) for s in grp["image_size"][()]) if "image_size" in grp else None
        view = self.dataset.database_view(name)
        image = read_image(view.image_path)
        feats = {k: v.astype(np.float32) for k, v in feats.items()}
        # from_arrays drops score-0 keypoints (batch padding): keep them, so that indices stay the group's
        feats["scores"] = np.maximum(feats["scores"], np.float32(1e-12))
        if "dense_descriptors" not in feats:
            data = load_image(view.image_path, {"resize_max": self.conf["source_resize_max"]})
            with torch.no_grad():
                feats["dense_descriptors"] = self.teacher().dense_forward(
                    torch.from_numpy(data["image"])[None].to(self.device))[0][0]
        src = SourceView.from_arrays(image, view.world_xyz(), view.camera, view.cam_from_world, feats,
                                     features_image_size=size, name=name, device=self.device)
        self.cache[name] = src
        while len(self.cache) > int(self.conf["source_cache"]):
            self.cache.popitem(last=False)
        return src


def teacher_global(global_model: GlobalModel, descriptors: np.ndarray, dense: np.ndarray) -> np.ndarray:
    """The global teacher over a view's revised features (D,): VLAD of its local descriptors (n, M), GeM of its
    dense map (n, h, w)."""
    raw = global_model.aggregate(descriptors if global_model.kind == "vlad" else dense)
    return global_model.transform(raw[None])[0]


class Describer:
    """The per-mode descriptor computation of one rendered view."""

    def __init__(self, mode: str, net, global_model: GlobalModel, target: Optional[str], conf: dict, device):
        self.mode, self.net, self.global_model, self.target, self.conf = mode, net, global_model, target, conf
        self.device = device
        self.teacher = None
        if mode == "render_image":
            tconf = dict(conf["teacher"])
            self.sampler = local_teacher(tconf["name"]).sampler
            self.teacher = get_model(tconf.pop("name"))({**tconf, "dense": True}).eval().to(device)

    def _global_from_net(self, g: torch.Tensor) -> np.ndarray:
        g = g.detach().double().cpu().numpy()
        if self.target == "raw":
            return self.global_model.transform(g)[0]
        return (g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12))[0].astype(np.float32)

    @torch.no_grad()
    def __call__(self, rendered: dict, camera: dict) -> tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
        """(local descriptors (n, M) float32, global descriptor (D,) float32, dense map (n, h, w) or None)."""
        inp = network_inputs([rendered], (camera["width"], camera["height"]))
        size = inp.pop("size")
        kp = rendered["keypoints"][None].float()
        gm = self.global_model
        if self.mode == "rendernet":
            pred = self.net(inp)
            dense = pred["dense_descriptors"]
            desc = rendernet_local_descriptors(self.net, pred, rendered, kp, size, self.conf["local_descriptors"])
            if self.conf["global_descriptor"] == "teacher":
                glob = teacher_global(gm, desc.cpu().numpy(), dense[0].cpu().numpy())
            else:
                glob = self._global_from_net(pred["global_descriptor"])
            return desc.cpu().numpy(), glob, dense[0].cpu().numpy()
        if self.mode == "projected":
            desc = rendered["descriptors"].float()
            if self.conf["global_descriptor"] == "teacher":
                if gm.kind == "vlad":
                    raw = gm.aggregate(desc.cpu().numpy())
                else:
                    f = rendered["features"][:, rendered["feature_mask"]].float()
                    raw = gm.aggregate(f[:, None].cpu().numpy())
                glob = gm.transform(raw[None])[0]
            else:
                glob = self._global_from_net(self.net(inp)["global_descriptor"])
            return desc.cpu().numpy(), glob, rendered["features"].cpu().numpy()
        # render_image: the teacher on the synthesised image
        image = self.net(inp)["image"]
        W, H = size
        if tuple(image.shape[-2:]) != (H, W):
            image = F.interpolate(image, (H, W), mode="bilinear", align_corners=False)
        pred = self.teacher({"image": image})
        dense = pred["dense_descriptors"]
        desc = self.sampler(dense, kp, size)[0]
        if gm.kind == "vlad":
            raw = gm.aggregate(pred["descriptors"][0][:, pred["scores"][0] > 0].cpu().numpy())
        else:
            raw = gm.aggregate(dense[0].cpu().numpy())
        return desc.cpu().numpy(), gm.transform(raw[None])[0], dense[0].cpu().numpy()

