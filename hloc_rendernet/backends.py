"""The pipelines' steps on one of two backends, hloc's own steps or this package's: one signature, the same files.

:func:`get_steps` (``"auto"``, ``"hloc"`` or ``"own"``) returns the pipeline's steps with one signature on both
backends, writing the same files: on ``hloc``, hloc's own ``extract_features``, ``pairs_from_retrieval``,
``match_features`` and ``localize_inloc`` (the stock baseline), with our models and confs registered
(:func:`hloc_rendernet.hloc_plugin.register`); on ``own``, this package's equivalents. A conf *name* is ours first
(``NN-mutual`` is our mutual NN on both backends, so that both write the same matches), else hloc's (``superglue``,
``netvlad``, ...; ``hloc:NN-mutual`` for hloc's own conf of a name we share); a conf *dict* is in this
package's vocabulary, its model translated to the registered one. On ``hloc``, localize_inloc runs with
pycolmap's RANSAC seeded as ours (it is unseeded in hloc) and falls back to our localize where its fixed
iPhone 7 camera does not hold or it would crash (:mod:`hloc_rendernet.hloc_localize`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from . import extract_features, extract_global, localize, match_features, pairs_from_retrieval, provenance
from .hloc_localize import _hloc_localize
from .hloc_plugin import fit_global, hloc_available, hloc_local_conf, hloc_match_conf, import_hloc, register
from .io import list_h5_names

BACKENDS = ("auto", "hloc", "own")


@dataclass(frozen=True)
class Steps:
    """The pipeline's steps on one backend; the same signatures and files on both."""

    backend: str
    extract_local: Callable[..., Path]
    extract_global: Callable[..., Path]
    pairs_from_retrieval: Callable[..., Path]
    match: Callable[..., Path]
    localize_baseline: Callable[..., Path]


def resolve_backend(backend: str = "auto") -> str:
    """'hloc' or 'own': auto is hloc where a recent enough hloc is importable."""
    if backend not in BACKENDS:
        raise ValueError(f"Unknown backend {backend!r} (one of {BACKENDS})")
    if backend == "auto":
        return "hloc" if hloc_available() else "own"
    if backend == "hloc":
        import_hloc()
    return backend


def _conf_own(confs: dict, conf, what: str) -> dict:
    if isinstance(conf, str):
        if conf not in confs:
            raise KeyError(f"Unknown {what} conf {conf!r} (ours: {sorted(confs)}; hloc's need backend='hloc')")
        return confs[conf]
    return conf


HLOC_NAME_PREFIX = "hloc:"  # "hloc:NN-mutual": hloc's own conf of a name we also use


def _conf_hloc(step: str, conf, ours: dict, translate: Callable[[dict], dict]) -> dict:
    """The hloc conf of a step: our conf name (ours first), ``hloc:<name>`` or another hloc conf name, or
    a dict of our vocabulary (its model translated to our registered one, other models unchanged)."""
    register()
    confs = importlib.import_module(f"hloc.{step}").confs
    if not isinstance(conf, str):
        return translate(conf)
    if conf.startswith(HLOC_NAME_PREFIX):
        conf = conf[len(HLOC_NAME_PREFIX):]
    elif conf in ours:
        return translate(ours[conf])
    if conf not in confs:
        raise KeyError(f"Unknown {step} conf {conf!r} (ours: {sorted(ours)}; hloc's, ours registered: {sorted(confs)})")
    return confs[conf]


def _names_list(names) -> list[str] | None:
    return None if names is None else extract_features.parse_image_list(names)


# ---- own backend

def _own_extract_local(conf, image_dir, export_dir=None, as_half=True, image_list=None, feature_path=None,
                       overwrite=False):
    conf = _conf_own(extract_features.confs, conf, "local features")
    return extract_features.main(conf, image_dir, export_dir, as_half, image_list, feature_path, overwrite)


def _own_extract_global(conf, image_dir, export_dir=None, db_list=None, query_list=None, local_features=None,
                        model_path=None, global_path=None, as_half=True, overwrite=False, local_conf=None):
    conf = _conf_own(extract_global.confs, conf, "global descriptor")
    return extract_global.main(conf, image_dir, export_dir, db_list, query_list, local_features, model_path,
                               global_path, as_half, overwrite)


def _own_pairs(descriptors, output, num_matched, query_prefix=None, query_list=None, db_prefix=None, db_list=None,
               db_descriptors=None, overwrite=False):
    return pairs_from_retrieval.main(descriptors, output, num_matched, query_prefix, query_list, db_prefix, db_list,
                                     db_descriptors, overwrite=overwrite)


def _own_match(conf, pairs, features, export_dir=None, matches=None, features_ref=None, overwrite=False):
    conf = _conf_own(match_features.confs, conf, "matcher")
    return match_features.main(conf, Path(pairs), features, export_dir, matches, features_ref, overwrite)


def _own_localize(dataset_dir, retrieval, features, matches, results, skip_matches=None, dataset=None, conf=None,
                  overwrite=False):
    return localize.main(dataset_dir, retrieval, features, matches, results, skip_matches, conf=conf, dataset=dataset,
                         overwrite=overwrite)


# ---- hloc backend

def _hloc_extract_local(conf, image_dir, export_dir=None, as_half=True, image_list=None, feature_path=None,
                        overwrite=False):
    from hloc import extract_features as h_extract
    hconf = _conf_hloc("extract_features", conf, extract_features.confs, hloc_local_conf)
    if feature_path is None:
        if export_dir is None:
            raise ValueError("Give either export_dir or feature_path")
        feature_path = Path(export_dir, hconf["output"] + ".h5")
    names = _names_list(image_list)
    ours = extract_features.confs[conf] if isinstance(conf, str) and conf in extract_features.confs else \
        conf if isinstance(conf, dict) else hconf
    rec = extract_features.record(ours, Path(image_dir), as_half)  # the own backend's: both write the same file
    provenance.prepare(feature_path, rec, overwrite, "features file")  # hloc then skips the names there
    path = Path(h_extract.main(hconf, Path(image_dir), None if export_dir is None else Path(export_dir), as_half,
                               names, Path(feature_path), False))
    provenance.write_record(path, rec)  # a sidecar: the file is hloc's
    return path


def _hloc_extract_global(conf, image_dir, export_dir=None, db_list=None, query_list=None, local_features=None,
                         model_path=None, global_path=None, as_half=True, overwrite=False, local_conf=None):
    """Ours (vlad, gem): fit on the database (ours), then hloc's extract_features on db + queries.
    An hloc global conf (netvlad, ...): hloc's extract_features alone."""
    from hloc import extract_features as h_extract
    if db_list is None:
        raise ValueError("db_list (database names, list or text file) is required")
    db_names = list(dict.fromkeys(extract_features.parse_image_list(db_list)))
    names = list(dict.fromkeys(db_names + (_names_list(query_list) or [])))
    if isinstance(conf, dict):
        ours = conf if conf["model"]["name"] in ("vlad", "gem") else None
    else:
        ours = extract_global.confs.get(conf)
    if ours is None:  # an hloc global conf (netvlad, ...), or "hloc:<name>"
        hconf = _conf_hloc("extract_features", conf, {}, hloc_local_conf)
    if global_path is None:
        if export_dir is None:
            raise ValueError("Give either export_dir or global_path")
        global_path = Path(export_dir, (ours or hconf)["output"] + ".h5")
    global_path = Path(global_path)
    refitted = False
    if ours is not None:
        if ours["model"]["name"] == "vlad" and local_features is None:
            local_features = _hloc_extract_local(local_conf or ours.get("local_features", "xfeat"), image_dir,
                                                 export_dir, image_list=names)
        if global_path.exists():
            provenance.check_owned(global_path, "extract_global", "global features file")
        hconf, model_path, refitted = fit_global(ours, image_dir, db_names, local_features, export_dir, model_path,
                                                 local_conf, overwrite, global_path)
        used = local_features if hconf["model"]["half_inputs"] else None
        rec = extract_global.record(ours, Path(image_dir), model_path, used, as_half)
    else:
        rec = provenance.make_record("extract_global", {**hconf, "as_half": as_half},
                                     {"images": provenance.root_identity(image_dir)})
    state = provenance.prepare(global_path, rec, overwrite, "global features file")
    global_path.parent.mkdir(parents=True, exist_ok=True)
    h_extract.main(hconf, Path(image_dir), None, as_half, names, global_path, state == "reuse" and refitted)
    provenance.write_record(global_path, rec)
    return global_path


def _hloc_pairs(descriptors, output, num_matched, query_prefix=None, query_list=None, db_prefix=None, db_list=None,
                db_descriptors=None, overwrite=False):
    from hloc import pairs_from_retrieval as h_pairs
    db_paths = [descriptors] if db_descriptors is None else (
        [db_descriptors] if isinstance(db_descriptors, (str, Path)) else list(db_descriptors))
    db_all = sorted({n for p in db_paths for n in list_h5_names(p)})
    db_names = pairs_from_retrieval.parse_names(db_prefix, db_list, db_all, "database")
    num_db = len(db_names)
    query_names = pairs_from_retrieval.parse_names(query_prefix, query_list, list_h5_names(descriptors), "query")
    rec = pairs_from_retrieval.record(Path(descriptors), [Path(p) for p in db_paths], query_names, db_names,
                                      num_matched, 0.0, False, 0.1)
    rec["conf"]["backend"] = "hloc"
    rec["conf_hash"] = provenance.sha256_of(rec["conf"])
    if provenance.prepare(output, rec, overwrite, "pairs file") == "reuse":
        return Path(output)
    h_pairs.main(Path(descriptors), Path(output), min(num_matched, num_db), query_prefix=query_prefix,
                 query_list=_names_list(query_list), db_prefix=db_prefix, db_list=_names_list(db_list),
                 db_descriptors=None if db_descriptors is None else [Path(p) for p in db_paths])
    provenance.write_record(Path(output), rec)
    return Path(output)


def _hloc_match(conf, pairs, features, export_dir=None, matches=None, features_ref=None, overwrite=False):
    from hloc import match_features as h_match
    hconf = _conf_hloc("match_features", conf, match_features.confs, hloc_match_conf)
    features = Path(features) if isinstance(features, Path) or Path(features).exists() else features
    fq = features if isinstance(features, Path) else Path(export_dir, features + ".h5")
    fr = fq if features_ref is None else Path(features_ref)
    if matches is None:
        matches = Path(export_dir, f'{fq.stem}_{hconf["output"]}_{Path(pairs).stem}.h5')
    ours = match_features.confs[conf] if isinstance(conf, str) and conf in match_features.confs else \
        conf if isinstance(conf, dict) else hconf
    rec = match_features.record(ours, fq, fr)
    provenance.prepare(matches, rec, overwrite, "matches file")  # hloc then skips the pairs there
    out = Path(h_match.main(hconf, Path(pairs), features, None if export_dir is None else Path(export_dir),
                             None if matches is None else Path(matches),
                             None if features_ref is None else Path(features_ref), False))
    provenance.write_record(out, rec)
    return out


def get_steps(backend: str = "auto") -> Steps:
    """The steps of the baseline on a backend: 'hloc' (hloc's own steps, our models registered),
    'own' (this package's), or 'auto' (hloc where importable).

    extract_local(conf, image_dir, export_dir=None, as_half=True, image_list=None, feature_path=None, overwrite=False)
    extract_global(conf, image_dir, export_dir=None, db_list=None, query_list=None, local_features=None,
                   model_path=None, global_path=None, as_half=True, overwrite=False, local_conf=None)
    pairs_from_retrieval(descriptors, output, num_matched, query_prefix=None, query_list=None, db_prefix=None,
                         db_list=None, db_descriptors=None)
    match(conf, pairs, features, export_dir=None, matches=None, features_ref=None, overwrite=False)
    localize_baseline(dataset_dir, retrieval, features, matches, results, skip_matches=None, dataset=None, conf=None)

    Each returns the path it wrote. ``local_conf`` is the extract_features conf of local_features
    (needed by the hloc backend, which recomputes XFeat inside the global model).
    """
    backend = resolve_backend(backend)
    if backend == "hloc":
        register()
        return Steps("hloc", _hloc_extract_local, _hloc_extract_global, _hloc_pairs, _hloc_match, _hloc_localize)
    return Steps("own", _own_extract_local, _own_extract_global, _own_pairs, _own_match, _own_localize)
