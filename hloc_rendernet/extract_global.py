"""Global descriptors learned on the database into an hloc global-feats.h5.

The chosen model (``gem`` or ``vlad``, see ``teachers/global_descriptors.py``) is fitted on the
database names only and saved to an .npz (or loaded from one), then applied to the database and
the queries; or (``--fixed_model``) a model fitted elsewhere, such as the generic global teacher that
training fits on its sequences, is applied as it is. Output: one group per name with ``global_descriptor``
(D,), float16 with ``as_half``.

- ``gem`` pools XFeat's dense map: read from ``local_features`` when it holds ``dense_descriptors``
  (written with the ``xfeat-dense`` conf), else computed from the images.
- ``vlad`` aggregates the sparse descriptors of ``local_features``; without it they are first
  extracted with ``extract_features.confs[conf['local_features']]`` into ``export_dir``.
"""

from __future__ import annotations

import argparse
import hashlib
import pprint
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import extract_features, filenames, logger, provenance
from .io import atomic_h5, list_h5_names, open_h5, write_group
from .teachers import get_model
from .teachers.global_descriptors import GlobalModel

confs = {
    "gem": {
        "output": "global-feats-xfeat-gem",
        "model": {"name": "gem", "p": 3.0, "signed": False, "pca_dim": None, "whiten": True},
        "xfeat": {"name": "xfeat", "max_keypoints": 4096, "detection_threshold": 0.05, "dense": True},
        "preprocessing": {"grayscale": False, "resize_max": 1024},
    },
    "vlad": {
        "output": "global-feats-xfeat-vlad",
        "model": {"name": "vlad", "num_words": 64, "seed": 0, "pca_dim": 256, "whiten": True},
        "local_features": "xfeat",  # extract_features conf used when no features file is given
    },
}


class H5Inputs(Sequence):
    """Lazy sequence of one dataset (e.g. ``descriptors`` (D, N)) of the named groups of an h5 file."""

    def __init__(self, path: Path, names: list[str], key: str):
        self.path, self.names, self.key = Path(path), list(names), key
        with open_h5(self.path, what="features file") as fd:
            missing = [n for n in self.names if n not in fd]
            if missing:
                raise KeyError(f"{len(missing)} image(s) are not in features file {self.path}, e.g. {missing[0]!r}")
            lacking = [n for n in self.names if key not in fd[n]]
            if lacking:
                hint = " (extract it with the 'xfeat-dense' conf)" if key == "dense_descriptors" else ""
                raise KeyError(f"Features file {self.path}: group {lacking[0]!r} has no {key!r}{hint}")

    def __len__(self):
        return len(self.names)

    def __getitem__(self, i):
        with open_h5(self.path, what="features file") as fd:
            return fd[self.names[i]][self.key][()].astype(np.float32)


class ImageDenseInputs(Sequence):
    """Lazy sequence of XFeat dense maps (64, h, w) of images, with the given preprocessing."""

    def __init__(self, image_dir: Path, names: list[str], xfeat_conf: dict, preprocessing: dict):
        self.image_dir, self.names, self.preprocessing = Path(image_dir), list(names), preprocessing
        extract_features.image_names(self.image_dir, self.names)  # every image exists
        self.device = "cuda" if torch.cuda.is_available() else "cpu"
        conf = {**xfeat_conf, "dense": True}
        self.model = get_model(conf["name"])(conf).eval().to(self.device)

    def __len__(self):
        return len(self.names)

    @torch.no_grad()
    def __getitem__(self, i):
        data = extract_features.load_image(self.image_dir / self.names[i], self.preprocessing)
        image = torch.from_numpy(data["image"])[None].to(self.device)
        return self.model({"image": image})["dense_descriptors"][0].cpu().numpy()


class _FirstN(Sequence):
    """The first n items of a sequence, lazily."""

    def __init__(self, seq: Sequence, n: int):
        self.seq, self.n = seq, n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if not 0 <= i < self.n:
            raise IndexError(i)
        return self.seq[i]


def _has_dataset(path: Path, names: list[str], key: str) -> bool:
    with open_h5(path, what="features file") as fd:
        return all(n in fd and key in fd[n] for n in names)


def _inputs(conf, image_dir, export_dir, names, local_features):
    kind = conf["model"]["name"]
    if kind == "gem":
        if local_features is not None and _has_dataset(local_features, names, "dense_descriptors"):
            return H5Inputs(local_features, names, "dense_descriptors")
        if local_features is not None:
            logger.info("%s has no dense descriptors: computing them from the images.", local_features)
        return ImageDenseInputs(image_dir, names, conf.get("xfeat", confs["gem"]["xfeat"]),
                                conf.get("preprocessing", confs["gem"]["preprocessing"]))
    if local_features is None:
        if export_dir is None:
            raise ValueError("VLAD needs local_features (a features.h5) or an export_dir to extract them into")
        local_conf = extract_features.confs[conf.get("local_features", "xfeat")]
        local_features = extract_features.main(local_conf, image_dir, export_dir, image_list=names)
    return H5Inputs(local_features, names, "descriptors")


def names_tag(names: list[str]) -> str:
    """A short hash of a list of names (which database a model was fitted on)."""
    return hashlib.sha1("\n".join(sorted(names)).encode()).hexdigest()[:16] + f"-{len(names)}"


def model_record(conf: dict, image_dir: Path, db_names: list[str], local_features: Path | None) -> dict:
    """The provenance record of a fitted global model (.npz, sidecar): the conf, the database it was fitted on
    (root and names) and the local features it read (their record)."""
    return provenance.make_record("fit_global", conf, {
        "db": provenance.dataset_identity(image_dir, db_names),
        "local_features": provenance.file_identity(local_features)})


def record(conf: dict, image_dir: Path, model_path: Path, local_features: Path | None, as_half: bool = True) -> dict:
    """The provenance record of a global-feats.h5: conf, the images' root, the fitted model's and the local
    features' identities (one group per name: names are added under the same record)."""
    return provenance.make_record("extract_global", {**conf, "as_half": as_half}, {
        "images": provenance.root_identity(image_dir), "model": provenance.file_identity(model_path),
        "local_features": provenance.file_identity(local_features)})


def load_or_fit(conf: dict, model_path: Path, db_inputs: Sequence, overwrite: bool = False, fitted_on: str = "",
                record: dict | None = None) -> tuple[GlobalModel, dict[int, np.ndarray], bool]:
    """The fitted model at model_path, or one fitted on db_inputs and saved there.

    record: its provenance record (:func:`model_record`): a stored model of another record is refused
    (:class:`provenance.ProvenanceError`) unless overwrite, which refits it; one without a record is never replaced.
    A stored model must also have the same conf and ``fitted_on`` tag (if both are set), else ValueError.
    Returns the model, the raw database descriptors computed while fitting (by index), and whether it was refitted.
    """
    model = GlobalModel(conf["model"])
    model.fitted_on = fitted_on
    if record is not None:  # "new": absent, or ours and deleted (refit); "reuse": load it
        overwrite = provenance.prepare(model_path, record, overwrite, "fitted global model") == "new"
    if model_path.exists() and not overwrite:
        loaded = GlobalModel.load(model_path)
        if loaded.conf != model.conf:
            raise ValueError(f"Global model {model_path} was fitted with {loaded.conf}, not {model.conf}: "
                             "pass overwrite=True to refit it")
        if fitted_on and loaded.fitted_on and loaded.fitted_on != fitted_on:
            raise ValueError(f"Global model {model_path} was fitted on another database list "
                             f"({loaded.fitted_on}, now {fitted_on}): pass overwrite=True to refit it")
        logger.info("Loaded the fitted %s model from %s.", loaded.kind, model_path)
        return loaded, {}, False
    logger.info("Fitting the %s model on %d database images.", model.kind, len(db_inputs))
    if model.kind == "vlad":
        model.fit_codebook(db_inputs)
    raw = {i: model.aggregate(x) for i, x in enumerate(tqdm(db_inputs, desc="database"))}
    model.fit_whitening(np.stack([raw[i] for i in range(len(db_inputs))]))
    model.save(model_path)
    if record is not None:
        provenance.write_record(model_path, record)
    logger.info("Saved the fitted model to %s.", model_path)
    return model, raw, True


def load_fixed(conf: dict, path: Path) -> GlobalModel:
    """A global model fitted elsewhere (e.g. train's ``global-teacher.npz``, fitted on the training sequences),
    applied as it is; its kind must be the conf's."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"fixed global model not found: {path}")
    try:
        model = GlobalModel.load(path)
    except Exception as e:  # a truncated or foreign .npz: say which file
        raise ValueError(f"fixed global model {path} cannot be read as a fitted global model: {e}") from e
    if model.kind != conf["model"]["name"]:
        raise ValueError(f"fixed global model {path} is a {model.kind!r} model, the conf names "
                         f"{conf['model']['name']!r}: use the conf of its kind")
    return model


def main(conf: dict, image_dir: Path, export_dir: Path | None = None, db_list=None, query_list=None,
         local_features: Path | None = None, model_path: Path | None = None, global_path: Path | None = None,
         as_half: bool = True, overwrite: bool = False, fixed_model: Path | None = None) -> Path:
    """Fit (or load) the global model on db_list, then write global descriptors of db_list + query_list.

    global_path defaults to ``export_dir / (conf['output'] + '.h5')``, model_path to
    ``<global_path stem>-model.npz`` beside it. Both carry a provenance record (:func:`model_record`,
    :func:`record`): under a matching one, names already in global_path are skipped (all recomputed if the model
    had to be fitted anew); another record is refused unless overwrite, which refits / rewrites.
    fixed_model: a model fitted elsewhere (:func:`load_fixed`), applied without fitting (model_path is ignored;
    global_path's record names this file, so the same output of another model is refused as usual).
    """
    logger.info(f"Extracting global descriptors with configuration:\n{pprint.pformat(conf)}")
    if db_list is None:
        raise ValueError("db_list (database names, list or text file) is required: the model is fitted on them")
    db_names = list(dict.fromkeys(extract_features.parse_image_list(db_list)))
    if not db_names:
        raise ValueError("db_list is empty")
    query_names = [] if query_list is None else extract_features.parse_image_list(query_list)
    names = list(dict.fromkeys(db_names + query_names))
    if global_path is None:
        if export_dir is None:
            raise ValueError("Give either export_dir or global_path")
        global_path = Path(export_dir, conf["output"] + ".h5")
    global_path = Path(global_path)
    if fixed_model is not None:
        model_path = Path(fixed_model)
    elif model_path is not None:
        model_path = Path(model_path)
    else:
        model_path = filenames.global_model(global_path)
    global_path.parent.mkdir(parents=True, exist_ok=True)
    if global_path.exists():  # refuse a file not ours before any work
        provenance.check_owned(global_path, "extract_global", "global features file")
    fixed = load_fixed(conf, model_path) if fixed_model is not None else None  # a wrong file: refused before any work

    inputs = _inputs(conf, image_dir, export_dir, names, local_features)
    used_features = inputs.path if isinstance(inputs, H5Inputs) else None
    if fixed is not None:
        model, raw, refitted = fixed, {}, False
        logger.info("Applying the fixed %s model %s (fitted on %s).", model.kind, model_path, model.fitted_on or "?")
    else:
        model, raw, refitted = load_or_fit(conf, model_path, _FirstN(inputs, len(db_names)), overwrite,
                                           names_tag(db_names), model_record(conf, image_dir, db_names, used_features))
    rec = record(conf, image_dir, model_path, used_features, as_half)
    todo = range(len(names))
    if provenance.prepare(global_path, rec, overwrite, "global features file") == "reuse":
        if refitted:  # same record, yet refitted (the model file was deleted): its descriptors may differ
            logger.info("The model was fitted anew: recomputing every descriptor in %s.", global_path)
        else:
            done = set(list_h5_names(global_path))
            todo = [i for i in todo if names[i] not in done]
    if not todo:
        logger.info("Skipping: every name is already in %s.", global_path)
        return global_path

    with atomic_h5(global_path, rec, "global features file") as out:  # crash-safe: see io.atomic_h5
        for i in tqdm(todo, desc="global"):
            r = raw[i] if i in raw else model.aggregate(inputs[i])
            desc = model.transform(r[None])[0]
            write_group(out.fd, names[i], {"global_descriptor": desc.astype(np.float16) if as_half else desc})
            out.tick()
    logger.info("Finished exporting %d global descriptors (dim %d) to %s.", len(todo), model.dim, global_path)
    return global_path


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image_dir", type=Path, required=True)
    parser.add_argument("--export_dir", type=Path)
    parser.add_argument("--conf", type=str, default="vlad", choices=list(confs))
    parser.add_argument("--db_list", type=Path, required=True)
    parser.add_argument("--query_list", type=Path)
    parser.add_argument("--local_features", type=Path)
    parser.add_argument("--model_path", type=Path)
    parser.add_argument("--global_path", type=Path)
    parser.add_argument("--fixed_model", type=Path,
                        help="apply this fitted model (e.g. train's pretrain/global-teacher.npz), fit none")
    parser.add_argument("--as_half", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    main(confs[args.conf], args.image_dir, args.export_dir, args.db_list, args.query_list, args.local_features,
         args.model_path, args.global_path, args.as_half, args.overwrite, args.fixed_model)
