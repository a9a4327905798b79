"""Compatibility of a checkpoint with the real database's files it writes virtual views into.

The virtual views' descriptors must be comparable with the real ones, so a checkpoint is checked against the
files before it is used (by :mod:`build_virtual_db`), and what is written takes the real groups' dtypes.

Teacher check
    The local teacher of features.h5 is the root attribute ``local_teacher`` when a writer set one, else the
    one implied by the real groups' descriptor dimension (64: xfeat, 256: superpoint); the global teacher is
    the fitted global model's kind. A checkpoint whose ``teachers`` (``{"local": ..., "global": ...}``) or whose
    descriptor / global dimensions disagree raises ValueError naming the checkpoint and the file
    (:func:`check_teachers`).

Global space
    The global descriptor must live where the real ones live (the fitted global model's PCA-whitened,
    L2-normalised space), so: when the checkpoint's global target is the *raw* teacher output (the aggregate
    before whitening; ``global_target: raw`` in the checkpoint's ``conf`` or ``extra``, or inferred when
    RenderNet_G's dimension is the raw one), RenderNet_G's output goes through the real database's fitted
    :class:`GlobalModel` (``transform``: the same mean, projection and L2); when it is the whitened output
    (``global_target: whitened``, or inferred from the dimension: the default, since the global teacher's output
    is whitened) it is written as it is, after checking that the checkpoint was trained against the same
    fitted model (its teachers' ``global_fitted_on`` tag against the model's ``fitted_on``; a GeM-shaped FC is
    swapped for the database's whitening, anything else raises, see :func:`match_global_space`).
    :func:`global_target` says which.

Dtypes
    :func:`reference_group` reads the dtypes, shapes and attributes of a real group of an hloc file, and
    :func:`cast_like` puts an array in the dtype the real groups store it in.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import h5py
import numpy as np
import torch

from . import logger
from .io import FormatError, open_h5
from .rendernet import checkpoint_teachers, whitening_head
from .teachers.global_descriptors import GlobalModel
from .teachers.local_teachers import teacher_dims, teacher_of_dim

LOCAL_TEACHER_DIMS = teacher_dims()  # the local teachers' interface: teachers/local_teachers.py


def reference_group(path: Path, what: str, keys) -> dict:
    """Dtypes, shapes and attrs of the first real (non-virtual) group of an hloc file that has ``keys``."""
    with open_h5(path, what=what) as fd:
        ref = None
        for name in fd:
            if name == "virtual" or name.startswith("__"):
                continue
            grp = fd[name]

            def first(g, prefix):  # nested names (database/cutouts/...): descend to a group with datasets
                if all(k in g and isinstance(g[k], h5py.Dataset) for k in keys):
                    return prefix, g
                for k in g:
                    if isinstance(g[k], h5py.Group):
                        found = first(g[k], f"{prefix}/{k}")
                        if found:
                            return found
                return None

            ref = first(grp, name) if isinstance(grp, h5py.Group) else None
            if ref:
                break
        if not ref:
            raise FormatError(f"{what} {path} has no real (non-virtual) group with {list(keys)}: build the real "
                              "database's file first")
        name, grp = ref
        info = {"name": name, "dtypes": {k: grp[k].dtype for k in grp if isinstance(grp[k], h5py.Dataset)},
                "shapes": {k: grp[k].shape for k in grp if isinstance(grp[k], h5py.Dataset)},
                "uncertainty": grp["keypoints"].attrs.get("uncertainty") if "keypoints" in grp else None,
                "root_attrs": dict(fd.attrs)}
    return info


def cast_like(x: np.ndarray, ref_dtypes: dict, key: str) -> np.ndarray:
    """x in the dtype the real groups store ``key`` in (``reference_group(...)["dtypes"]``), as written to the file."""
    dtype = ref_dtypes.get(key)
    return np.ascontiguousarray(x.astype(dtype) if dtype is not None else x)


def local_teacher_of(features_ref: dict) -> tuple[Optional[str], int]:
    """(the local teacher name of features.h5 or None when unknown, its descriptor dimension)."""
    dim = int(features_ref["shapes"]["descriptors"][0])
    name = features_ref["root_attrs"].get("local_teacher")
    name = name.decode() if isinstance(name, bytes) else name
    return (str(name) if name is not None else teacher_of_dim(dim)), dim


def check_teachers(ckpt: dict, ckpt_path: Path, features: Path, features_ref: dict, global_model: GlobalModel,
                   global_model_path: Path, model_conf: Optional[dict], check_global: bool = True):
    """Raise ValueError where the checkpoint's teachers or dimensions disagree with the database's files
    (the global teacher only with ``check_global``: where RenderNet_G's output is used)."""
    teachers = ckpt.get("teachers") or {}
    teachers = teachers if isinstance(teachers, dict) else {"local": teachers}
    file_teacher, dim = local_teacher_of(features_ref)
    ck_local = teachers.get("local")
    if ck_local is not None:
        ck_dim = LOCAL_TEACHER_DIMS.get(str(ck_local))
        stamped = features_ref["root_attrs"].get("local_teacher")
        if (stamped is not None and str(ck_local) != file_teacher) or (ck_dim is not None and ck_dim != dim):
            raise ValueError(
                f"Teacher mismatch: checkpoint {ckpt_path} was trained with local teacher {ck_local!r}"
                f"{f' ({ck_dim}-d)' if ck_dim else ''}, but features file {features} holds "
                f"{file_teacher or 'unknown'} descriptors ({dim}-d, group {features_ref['name']!r}): "
                "its virtual descriptors would not match the real ones")
    if model_conf is not None and int(model_conf.get("descriptor_dim", dim)) != dim:
        raise ValueError(f"Teacher mismatch: checkpoint {ckpt_path} outputs {model_conf['descriptor_dim']}-d local "
                         f"descriptors, features file {features} holds {dim}-d ones (group {features_ref['name']!r})")
    ck_global = teachers.get("global")
    if check_global and ck_global is not None and str(ck_global) != global_model.kind:
        raise ValueError(f"Teacher mismatch: checkpoint {ckpt_path} was trained with global teacher {ck_global!r}, "
                         f"but the global features were made by a {global_model.kind!r} model ({global_model_path})")


def match_global_space(net, ckpt: dict, global_model: GlobalModel, global_model_path: Path, path):
    """Make RenderNet_G's whitened output live in the database's space, or raise.

    A checkpoint whose teachers say ``global_fitted_on`` (the tag of the global model it was trained against)
    other than the database model's ``fitted_on`` was trained in another PCA space. With a GeM-shaped head (FC
    k -> m fed by the pooled k-d feature, k = the whitening's input) the FC is swapped for the database's
    whitening (as fine-tuning does); otherwise ValueError (fine-tune against the database's global model).
    """
    teachers = checkpoint_teachers(ckpt)
    trained_on, db_on = teachers.get("global_fitted_on"), global_model.fitted_on
    if not trained_on or not db_on or str(trained_on) == str(db_on):
        return
    conf = net.conf
    if conf.get("global_head_dim") == global_model.projection.shape[1] and not conf.get("residual_global"):
        w, b = whitening_head(global_model)
        with torch.no_grad():
            net.fc.weight.copy_(w.to(net.fc.weight))
            net.fc.bias.copy_(b.to(net.fc.bias))
        logger.info("RenderNet_G of %s was trained against the global model %r; its FC is replaced by the "
                    "whitening of the database's model %s (%r).", path, trained_on, global_model_path, db_on)
        return
    raise ValueError(f"Global space mismatch: checkpoint {path} was trained against a global model fitted on "
                     f"{trained_on!r}, the database's global model {global_model_path} was fitted on {db_on!r}: its "
                     "global descriptors would not be comparable; fine-tune it with the database's global model "
                     "(train's finetune.global_model_path)")


def global_target(ckpt: dict, model_conf: dict, global_model: GlobalModel, forced: Optional[str], path) -> str:
    """'raw' or 'whitened': what RenderNet_G was trained to output (see the module docstring)."""
    m = int(model_conf["global_dim"])
    raw_dim = int(np.asarray(global_model.mean).shape[-1])
    stated = forced or (ckpt.get("conf") or {}).get("global_target") or (ckpt.get("extra") or {}).get("global_target")
    if stated is not None:
        if stated not in ("raw", "whitened"):
            raise ValueError(f"{path}: global_target must be 'raw' or 'whitened', got {stated!r}")
        need = raw_dim if stated == "raw" else global_model.dim
        if m != need:
            raise ValueError(f"Teacher mismatch: checkpoint {path} outputs {m}-d global descriptors as its {stated} "
                             f"target, the fitted global model's {stated} descriptors are {need}-d")
        return stated
    if m == global_model.dim:
        return "whitened"
    if m == raw_dim:
        return "raw"
    raise ValueError(f"Teacher mismatch: checkpoint {path} outputs {m}-d global descriptors; the fitted global "
                     f"model gives {global_model.dim}-d (whitened) or {raw_dim}-d (raw) ones")
