"""Offline global-descriptor teachers over XFeat, learned on the database.

Two candidates, each an aggregation followed by PCA whitening learned on the database:

- ``gem``: generalised-mean pooling (p = 3) of XFeat's dense descriptor map (each cell L2-normalised
  first; ``signed`` pools ``sign(x)|x|^p`` so that negative channels are not clipped away), L2;
- ``vlad``: VLAD of XFeat's sparse descriptors over a k-means codebook (64 words, seeded) learned on
  the database descriptors, intra-normalised, signed square root, L2.

Then PCA whitening (projection learned on the database) and L2. The fit / apply split:

    model = GlobalModel({"name": "vlad"})
    model.fit(db_inputs)             # codebook (vlad) then whitening, from the database only
    model.save("vlad.npz"); model = GlobalModel.load("vlad.npz")
    desc = model(inputs)             # (N, dim) float32, L2-normalised

where an input is a dense map (64, h, w) for ``gem`` and local descriptors (64, N) (hloc's layout)
for ``vlad``; ``db_inputs`` may be any sequence (e.g. one that reads features.h5 lazily).
Everything is deterministic: the k-means is seeded, the PCA signs are fixed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .. import logger
from ..conf import merge_conf
from .base_model import BaseModel
from .xfeat import XFeat

FORMAT_VERSION = 1

DEFAULTS = {
    "gem": {"name": "gem", "p": 3.0, "signed": False, "pca_dim": None, "whiten": True, "whiten_reg": 0.0},
    "vlad": {"name": "vlad", "num_words": 64, "seed": 0, "kmeans_iters": 25, "max_train_descriptors": 100_000,
             "pca_dim": 256, "whiten": True, "whiten_reg": 0.0},
}


def gem(dense: torch.Tensor, p: float = 3.0, signed: bool = False, eps: float = 1e-6) -> torch.Tensor:
    """GeM of a dense map (B, D, h, w) or (D, h, w), each cell L2-normalised first -> (B, D) or (D,), L2."""
    x = torch.as_tensor(dense).float()
    squeeze = x.dim() == 3
    x = F.normalize(x[None] if squeeze else x, dim=1).flatten(2)  # (B, D, hw)
    if signed:
        m = (x.sign() * x.abs().pow(p)).mean(-1)
        g = m.sign() * m.abs().pow(1.0 / p)
    else:
        g = x.clamp(min=eps).pow(p).mean(-1).pow(1.0 / p)
    g = F.normalize(g, dim=-1)
    return g[0] if squeeze else g


def _sq_dists(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Squared L2 distances (N, K) of rows of x (N, D) to rows of c (K, D)."""
    return np.maximum((x * x).sum(1)[:, None] - 2 * x @ c.T + (c * c).sum(1)[None], 0)


def kmeans(x: np.ndarray, k: int, iters: int = 25, seed: int = 0) -> np.ndarray:
    """Seeded k-means (k-means++ init, Lloyd iterations) of x (N, D) -> centroids (k, D) float64."""
    x = np.asarray(x, np.float64)
    if len(x) < k:
        raise ValueError(f"k-means needs at least {k} descriptors, got {len(x)}")
    rng = np.random.default_rng(seed)
    centers = np.empty((k, x.shape[1]))
    centers[0] = x[rng.integers(len(x))]
    d2 = _sq_dists(x, centers[:1])[:, 0]
    for i in range(1, k):
        prob = d2 / d2.sum() if d2.sum() > 0 else None
        centers[i] = x[rng.choice(len(x), p=prob)]
        d2 = np.minimum(d2, _sq_dists(x, centers[i:i + 1])[:, 0])
    for _ in range(iters):
        dist = _sq_dists(x, centers)
        assign = dist.argmin(1)
        counts = np.bincount(assign, minlength=k)
        sums = np.zeros_like(centers)
        np.add.at(sums, assign, x)
        new = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], centers)
        empty = np.flatnonzero(counts == 0)
        if len(empty):  # re-seed empty words at the points worst served
            far = np.argsort(-dist[np.arange(len(x)), assign], kind="stable")[: len(empty)]
            new[empty] = x[far]
        if np.allclose(new, centers, rtol=0, atol=1e-10):
            break
        centers = new
    return centers


def vlad(descriptors: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """VLAD of local descriptors (D, N) (hloc's layout) over a codebook (K, D) -> (K * D,) float64.

    Hard assignment, residual sums, intra-normalisation, signed square root, L2.
    """
    x = np.asarray(descriptors, np.float64).T
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    x = x[norm[:, 0] > 0] / norm[norm[:, 0] > 0]  # zero (padding) descriptors are dropped
    K, D = codebook.shape
    if len(x) == 0:
        return np.zeros(K * D)
    onehot = np.zeros((len(x), K))
    onehot[np.arange(len(x)), _sq_dists(x, codebook).argmin(1)] = 1
    v = onehot.T @ x - onehot.sum(0)[:, None] * codebook  # (K, D)
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    v = (np.sign(v) * np.sqrt(np.abs(v))).reshape(K * D)
    return v / max(np.linalg.norm(v), 1e-12)


def fit_pca_whitening(x: np.ndarray, dim: int | None, whiten: bool = True, reg: float = 0.0):
    """PCA (optionally whitening) of x (N, D) -> mean (D,), projection (d, D), eigenvalues (d,).

    d = min(dim, D, rank of the centred data); ``reg`` adds ``reg * mean(eigenvalues)`` before whitening.
    Each component's sign makes its largest-magnitude entry positive (deterministic output).
    """
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        raise ValueError(f"PCA whitening needs at least 2 database descriptors, got {len(x)}")
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    eig = s**2 / len(x)
    rank = int((eig > 1e-10 * eig[0]).sum()) if eig[0] > 0 else 0
    if rank == 0:
        raise ValueError("PCA whitening: all database descriptors are identical")
    d = min(rank, dim or rank)
    vt, eig = vt[:d], eig[:d]
    vt *= np.sign(vt[np.arange(d), np.abs(vt).argmax(1)])[:, None]
    proj = vt / np.sqrt(eig + reg * eig.mean())[:, None] if whiten else vt
    return mean, proj, eig


class GlobalModel:
    """A fitted global-descriptor model (``gem`` or ``vlad``): aggregation + PCA whitening, saved as .npz."""

    def __init__(self, conf: dict):
        kind = conf.get("name")
        if kind not in DEFAULTS:
            raise ValueError(f"Unknown global model {kind!r} (known: {sorted(DEFAULTS)})")
        self.conf = merge_conf(DEFAULTS[kind], conf, f"global model {kind!r}")
        self.kind = kind
        self.codebook: np.ndarray | None = None
        self.mean: np.ndarray | None = None
        self.projection: np.ndarray | None = None
        self.eigenvalues: np.ndarray | None = None
        self.fitted_on = ""  # free-form tag of the training set (extract_global stores a hash of the db names)

    @property
    def input_key(self) -> str:
        """Which XFeat output an input is: ``dense_descriptors`` (64, h, w) or ``descriptors`` (64, N)."""
        return "dense_descriptors" if self.kind == "gem" else "descriptors"

    @property
    def dim(self) -> int | None:
        return None if self.projection is None else len(self.projection)

    @property
    def is_fitted(self) -> bool:
        return self.projection is not None

    def fit_codebook(self, db_inputs: Sequence[np.ndarray]) -> np.ndarray:
        """k-means codebook (K, D) on a seeded subsample of the database's local descriptors (vlad only)."""
        c = self.conf
        rng = np.random.default_rng(c["seed"])
        per_image = int(np.ceil(c["max_train_descriptors"] / max(len(db_inputs), 1)))
        sample = []
        for desc in db_inputs:
            x = np.asarray(desc, np.float32).T
            if len(x) > per_image:
                x = x[np.sort(rng.choice(len(x), per_image, replace=False))]
            sample.append(x)
        sample = np.concatenate(sample, 0) if sample else np.zeros((0, 0))
        if len(sample) < c["num_words"]:
            raise ValueError(f"VLAD: the database has {len(sample)} local descriptors, "
                             f"fewer than the {c['num_words']} words to learn")
        logger.info(f"VLAD: k-means of {len(sample)} database descriptors into {c['num_words']} words.")
        sample /= np.maximum(np.linalg.norm(sample, axis=1, keepdims=True), 1e-12)
        self.codebook = kmeans(sample, c["num_words"], c["kmeans_iters"], c["seed"])
        return self.codebook

    def aggregate(self, x) -> np.ndarray:
        """Raw (un-whitened) descriptor of one input -> (D_raw,) float64."""
        if self.kind == "gem":
            return gem(torch.as_tensor(np.asarray(x, np.float32)), self.conf["p"], self.conf["signed"]).double().numpy()
        if self.codebook is None:
            raise RuntimeError("VLAD: fit the codebook (fit or fit_codebook) or load a fitted model first")
        return vlad(x, self.codebook)

    def fit_whitening(self, raw_db: np.ndarray) -> "GlobalModel":
        """Learn the PCA whitening on raw database descriptors (N, D_raw)."""
        c = self.conf
        self.mean, self.projection, self.eigenvalues = fit_pca_whitening(raw_db, c["pca_dim"], c["whiten"],
                                                                         c["whiten_reg"])
        logger.info(f"{self.kind}: PCA whitening {raw_db.shape[1]} -> {self.dim} dims on {len(raw_db)} images.")
        return self

    def fit(self, db_inputs: Sequence) -> "GlobalModel":
        """Codebook (vlad) and whitening from the database inputs; returns self."""
        if self.kind == "vlad":
            self.fit_codebook(db_inputs)
        return self.fit_whitening(np.stack([self.aggregate(x) for x in db_inputs]))

    def transform(self, raw: np.ndarray) -> np.ndarray:
        """Whitened, L2-normalised descriptors (N, dim) float32 of raw descriptors (N, D_raw)."""
        if not self.is_fitted:
            raise RuntimeError(f"{self.kind}: the model is not fitted (call fit or load)")
        y = (np.asarray(raw, np.float64) - self.mean) @ self.projection.T
        return (y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-12)).astype(np.float32)

    def __call__(self, inputs: Sequence) -> np.ndarray:
        """Descriptors (N, dim) of a sequence of inputs."""
        return self.transform(np.stack([self.aggregate(x) for x in inputs]))

    def save(self, path: Path) -> Path:
        """Write the fitted model to an .npz (atomically)."""
        if not self.is_fitted:
            raise RuntimeError("Cannot save a global model that is not fitted")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {"conf": np.array(json.dumps(self.conf, sort_keys=True)), "version": np.array(FORMAT_VERSION),
                  "mean": self.mean, "projection": self.projection, "eigenvalues": self.eigenvalues,
                  "fitted_on": np.array(self.fitted_on)}
        if self.codebook is not None:
            arrays["codebook"] = self.codebook
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: Path) -> "GlobalModel":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"Global model file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
            model = cls(json.loads(str(data["conf"])))
        except Exception as e:  # noqa: BLE001 - any failure here means a bad file
            raise ValueError(f"{path} is not a global model saved by GlobalModel.save: {e}") from e
        model.mean, model.projection, model.eigenvalues = data["mean"], data["projection"], data["eigenvalues"]
        model.codebook = data.get("codebook")
        model.fitted_on = str(data.get("fitted_on", ""))
        if model.kind == "vlad" and model.codebook is None:
            raise ValueError(f"{path}: VLAD model without a codebook")
        return model


class _GlobalTeacher(BaseModel):
    """XFeat + a fitted GlobalModel; input ``image`` (B, C, H, W) -> ``global_descriptor`` (B, dim)."""

    default_conf = {"model_path": None, "xfeat": {}}
    required_inputs = ["image"]
    kind = ""

    def _init(self, conf):
        if conf["model_path"] is None:
            raise ValueError(f"{type(self).__name__} needs conf['model_path'], a model fitted by extract_global")
        self.global_model = GlobalModel.load(conf["model_path"])
        if self.global_model.kind != self.kind:
            raise ValueError(f"{conf['model_path']} holds a {self.global_model.kind!r} model, not {self.kind!r}")
        self.xfeat = XFeat({**conf["xfeat"], "dense": self.kind == "gem"})

    @torch.no_grad()
    def _forward(self, data):
        pred = self.xfeat({"image": data["image"]})
        if self.kind == "gem":
            inputs = [x.cpu().numpy() for x in pred["dense_descriptors"]]
        else:  # drop the padding of a batch
            inputs = [d[:, s > 0].cpu().numpy() for d, s in zip(pred["descriptors"], pred["scores"])]
        desc = self.global_model(inputs)
        return {"global_descriptor": torch.from_numpy(desc).to(data["image"].device)}


class GeM(_GlobalTeacher):
    kind = "gem"


class VLAD(_GlobalTeacher):
    kind = "vlad"
