"""RenderNet's steps for an hloc script: the virtual database, retrieval over it, VA and PR, around hloc's own calls.

    from hloc import match_features, pairs_from_retrieval
    from hloc_rendernet import hloc_plugin, hloc_va
    # ... hloc's InLoc baseline (docs/hloc.md): feature_path, global_path (hloc_plugin.fit_global), matcher_conf
    conf = {**hloc_va.confs["rendernet"], "teacher": "xfeat", "checkpoint": CKPT}
    vdb = hloc_va.build_virtual_db(conf, dataset, feature_path, global_path, outputs, matches=match_path)
    retrieval = hloc_va.retrieval_descriptors(vdb, queries)
    pairs_from_retrieval.main(retrieval, va_pairs, num_matched=40, query_list=queries, db_list=vdb["db_names"])
    va_matches = match_features.main(matcher_conf, va_pairs, vdb["features"], matches=vdb["matches"])
    hloc_va.localize(conf, dataset, va_pairs, vdb, va_matches, results_va)                          # VA
    hloc_va.localize(conf, dataset, va_pairs, vdb, va_matches, results_pr, refine_matcher=matcher_conf)  # VA + PR

Each call takes hloc's files and confs and returns paths (``build_virtual_db`` a dict of them), as hloc's steps do:

- :func:`build_virtual_db` copies the hloc features and global files (and the fitted global model) into
  ``outputs/<conf output>/`` and writes the virtual views into the copies (:mod:`build_virtual_db`: hloc's schema,
  every dataset in the real groups' dtype, ``image_size`` and ``scores`` included, so that any hloc matcher reads
  a virtual view as an image), plus ``virtual-geometry.h5``; hloc's own files are never written. A file that hloc
  wrote carries no record of ours: its copy gets one naming the original's content (sha256), so that a rerun
  reuses the copy while the original is unchanged and refuses a stale copy otherwise.
- :func:`retrieval_descriptors` writes the descriptors that the VA rows rank by, whitened by a PCA learned on the
  real and virtual database descriptors together (:func:`pairs_from_retrieval.whitened`), into a global file of
  their own: hloc's ``pairs_from_retrieval.main`` then ranks real and virtual views as
  ``pairs_from_retrieval.main(..., whiten=True)`` does, the same operands of the same product.
- hloc's ``match_features.main`` matches the VA pairs with any hloc matcher conf, into ``vdb["matches"]``: a copy
  of the baseline's matches of the same conf that :func:`build_virtual_db` makes (hloc then matches only the pairs
  not in it, the query-virtual ones; the baseline's file, which its results' records name, never changes), or a
  new file (every pair matched).
- :func:`localize` is :mod:`localize` with the virtual geometry (VA: real and virtual 2D-3D correspondences,
  the VA rows' per-view hypotheses) and, with ``refine_matcher``, pose refinement whose matcher is that hloc
  match_features conf, loaded and run through hloc's matcher interface
  (:class:`~hloc_rendernet.pose_refinement.PoseRefiner`).

**Confs** (:data:`confs`): ``rendernet`` (the ``VA (RenderNet)`` and ``VA + PR`` rows of :mod:`pipelines.rendernet`)
and ``rendernet-projected`` (``VA (RenderNet w/o local)``). ``teacher`` names the hloc extract_features conf of the
local features (``xfeat``, ``superpoint_inloc``, ...): the checkpoint's teacher must be that one
(:func:`check_conf`). They are not added to hloc's tables: hloc's ``extract_features`` and ``match_features``
confs describe a model run on images or on image pairs, and a virtual database is neither; PR's matcher is an hloc
``match_features`` conf, which is where matchers live.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from . import build_virtual_db as vdb_step
from .compat import local_teacher_of, reference_group
from . import filenames, localize as localize_step, logger, provenance
from .conf import merge_conf
from .datasets.inloc import InLocDataset
from .extract_features import parse_image_list
from .io import atomic_h5, find_pair, list_h5_names, open_h5, parse_retrieval, write_group
from .pairs_from_retrieval import read_descriptors, whitened
from .pose_refinement import PoseRefiner
from .rendernet import checkpoint_teachers, load_checkpoint
from .teachers.local_teachers import find_local_teacher, local_teacher

# The global descriptor of a virtual view in the VA rows: the database's global teacher (its fitted VLAD / GeM) on
# the view's own local descriptors (RenderNet_L's revised ones; the projected ones for "w/o local"), since the
# learned RenderNet_G does not learn our database-fitted VLAD (see the README): its row is kept beside them.
TEACHER_GLOBAL = {"global_descriptor": "teacher"}
# The PnP of the VA rows (over localize.confs["inloc"]): besides the pooled RANSAC, one RANSAC per retrieved view,
# the hypothesis most pooled correspondences agree with kept (localize.estimate_pose). Chosen on the development
# set (the demo seeds); the "Baseline (per-view hypotheses)" row gives the stock baseline the same PnP, so that
# the table separates what VA adds from what the PnP adds.
VA_LOCALIZATION = {"hypotheses": "per_view"}

default_conf = {
    "output": "virtual-rendernet",  # the folder in outputs that holds the copies and the virtual views
    "teacher": "xfeat",             # the hloc extract_features conf (or our teacher name) of the local features
    "checkpoint": None,             # the RenderNet checkpoint (rendernet mode, PR)
    "mode": "rendernet",            # build_virtual_db's mode
    "build": {},                    # build_virtual_db's conf
    "virtual_views": None,          # the virtual views' conf (None: confs/virtual_views.yaml)
    "localize": {},                 # over localize.confs["inloc"]
    "refine": {},                   # PoseRefiner's conf (its matcher comes from localize's refine_matcher)
}
confs = {
    "rendernet": {**default_conf, "build": dict(TEACHER_GLOBAL), "localize": dict(VA_LOCALIZATION)},
    "rendernet-projected": {**default_conf, "output": "virtual-projected", "mode": "projected",
                            "build": dict(TEACHER_GLOBAL), "localize": dict(VA_LOCALIZATION)},
}
SECTIONS = ("build", "localize", "refine")


def resolve_conf(conf: dict) -> dict:
    """conf over :data:`default_conf` (unknown keys refused; its sections take their steps' keys, checked there)."""
    return merge_conf(default_conf, conf, "hloc_va conf", open_sections=SECTIONS, whole=("virtual_views",))


def check_conf(conf: dict) -> dict:
    """The resolved conf, after checking that its ``teacher`` is known and is the checkpoint's (ValueError naming
    both) and that the mode has the checkpoint it needs."""
    conf = resolve_conf(conf)
    spec = local_teacher(conf["teacher"])  # ValueError naming the known teachers
    ckpt = conf["checkpoint"]
    if ckpt is None:
        if conf["mode"] != "projected":
            raise ValueError(f"hloc_va conf {conf['output']!r}: mode {conf['mode']!r} needs a RenderNet "
                             "checkpoint (conf 'checkpoint')")
        return conf
    if not Path(ckpt).is_file():
        raise FileNotFoundError(f"hloc_va conf {conf['output']!r}: RenderNet checkpoint {ckpt} not found")
    trained = checkpoint_teachers(load_checkpoint(ckpt)).get("local")
    trained_spec = find_local_teacher(trained)
    if trained is not None and (trained_spec is None or trained_spec.name != spec.name):
        raise ValueError(f"Teacher mismatch: checkpoint {ckpt} was trained with local teacher {trained!r}, the conf "
                         f"names the local features of {conf['teacher']!r} ({spec.name}): train RenderNet with the "
                         "teacher of your features (train's teachers.local), or name the right conf")
    return conf


def _dataset(dataset, cache_dir: Path):
    return InLocDataset(dataset, cache_dir=cache_dir) if isinstance(dataset, (str, Path)) else dataset


def _adopted(path: Path, step: str, teacher: str) -> dict | None:
    """The record a copy of another tool's file gets (None where the file has ours): the original's content."""
    if provenance.read_record(path) is not None:
        return None
    return provenance.make_record(step, {"made_by": "hloc", "teacher": teacher},
                                  {"file": provenance.file_identity(path)})


def check_matched(pairs: Path, matches: Path, skip_matches: int = 10) -> dict[str, int]:
    """{query: its most matches with one retrieved view} of a pairs file's queries; ValueError naming the queries
    none of whose retrieved views has ``skip_matches`` matches. hloc's ``localize_inloc`` skips such views and then
    stops on numpy's "need at least one array to concatenate" without naming the query; call this before it.
    A pair missing from the matches file is a KeyError naming both files."""
    best = {}
    with open_h5(matches, what="matches file") as fd:
        for query, retrieved in parse_retrieval(pairs).items():
            counts = []
            for r in retrieved:
                try:
                    key, _ = find_pair(fd, query, r)
                except KeyError:
                    raise KeyError(f"pair ({query}, {r}) of {pairs} is not in matches file {matches}: match the "
                                   "pairs file first") from None
                counts.append(int(np.count_nonzero(fd[key]["matches0"][()] > -1)))
            best[query] = max(counts, default=0)
    short = sorted(q for q, n in best.items() if n < skip_matches)
    if short:
        raise ValueError(f"{len(short)} of {len(best)} queries of {pairs} have no retrieved view with {skip_matches} "
                         f"matches in {matches} (e.g. {short[0]}: at most {best[short[0]]}); hloc's localize_inloc "
                         "cannot localize them: lower skip_matches, extract more keypoints, or localize with "
                         "hloc_rendernet.localize, which reports such queries as failures")
    return best


def build_virtual_db(conf: dict, dataset, features: Path, global_features: Path, outputs: Path,
                     matches: Path | None = None, views: list[dict] | None = None, overwrite: bool = False) -> dict:
    """The virtual database of ``conf`` into copies of the hloc files in ``outputs / conf['output']``.

    dataset: the InLoc-layout root (or an InLocDataset); features, global_features: the database's hloc files
    (the global file with the ``<stem>-model.npz`` that ``hloc_plugin.fit_global`` saved beside it); matches: the
    baseline's matches, copied for hloc's match_features to add the VA pairs to (it matches only the pairs not in
    the file: the query-virtual ones), so that the baseline's own file never changes; views: the virtual views to
    build (``virtual_views.sample_poses``' dicts, or ``virtual_views.poses_from_file``'s), default sampled with the
    conf's ``virtual_views``.
    Returns {"features", "global_features", "global_model", "geometry" (, "matches"): paths, "virtual_names": the
    views built, "db_names": the real database names and the virtual ones, the database a VA retrieval ranks}.
    """
    conf = check_conf(conf)
    features, global_features = Path(features), Path(global_features)
    for path, what in ((features, "features file"), (global_features, "global features file")):
        if not path.is_file():
            raise FileNotFoundError(f"{what} {path} not found: run hloc's extract_features first")
    model = filenames.global_model(global_features)
    if not model.is_file():
        raise FileNotFoundError(f"fitted global model {model} not found beside {global_features}: the VA rows need a "
                                "global model fitted on the database (hloc_plugin.fit_global), so that the virtual "
                                "views' descriptors live in the real ones' space")
    spec, dim = local_teacher(conf["teacher"]), local_teacher_of(reference_group(features, "features file",
                                                                                 ("keypoints", "descriptors")))[1]
    if spec.descriptor_dim != dim:
        raise ValueError(f"hloc_va conf {conf['output']!r} names the local features of {conf['teacher']!r} "
                         f"({spec.descriptor_dim}-d descriptors), features file {features} holds {dim}-d ones: name "
                         "the conf the features were extracted with")
    folder = Path(outputs) / conf["output"]
    dataset = _dataset(dataset, Path(outputs))
    copies = {}
    sources = [("features", features, "extract_features"), ("global_features", global_features, "extract_global"),
               ("global_model", model, "extract_global")]
    if matches is not None:
        if not Path(matches).is_file():
            raise FileNotFoundError(f"matches file {matches} not found: match the baseline's pairs first")
        sources.append(("matches", Path(matches), "hloc_matches"))  # "match_features" is our matcher's record
    for key, src, step in sources:
        copies[key] = provenance.copy_file(src, folder / src.name, overwrite,
                                           record=_adopted(src, step, conf["teacher"]))
    geometry = vdb_step.main(getattr(dataset, "root", None), copies["features"], copies["global_features"],
                             conf["checkpoint"], folder, mode=conf["mode"], conf=conf["build"], dataset=dataset,
                             views=views, virtual_conf=conf["virtual_views"], overwrite=overwrite)
    virtual = list_h5_names(geometry)
    real = dataset.database_names()
    return {**copies, "geometry": geometry, "virtual_names": virtual, "db_names": real + virtual}


def retrieval_descriptors(vdb: dict, query_list, output: Path | None = None, whiten_reg: float = 0.1,
                          num_matched: int | None = None, overwrite: bool = False) -> Path:
    """A global file of the queries' and the database's (real + virtual) whitened descriptors, for hloc's
    ``pairs_from_retrieval.main``; returns its path (default: ``retrieval-<global file name>`` beside the copy).

    The vectors are the operands of ``pairs_from_retrieval.main(..., whiten=True)``'s similarity, float32, so hloc's
    product ranks the views as ours does. hloc keeps no view of similarity below 0 (its ``min_score``), ours does
    when whitening: with ``num_matched``, the queries that have fewer views at or above 0 are logged.
    """
    global_features = Path(vdb["global_features"])
    output = Path(output) if output is not None else global_features.with_name("retrieval-" + global_features.name)
    queries, db = parse_image_list(query_list), list(vdb["db_names"])
    rec = provenance.make_record("retrieval_descriptors", {"whiten_reg": whiten_reg},
                                 {"global_features": provenance.file_identity(global_features),
                                  "queries": provenance.names_sha256(queries), "db": provenance.names_sha256(db)})
    if provenance.prepare(output, rec, overwrite, "retrieval descriptors file") == "reuse":
        logger.info("Reusing %s: whitened from the same descriptors.", output)
        return output
    name2file = {n: 0 for n in list_h5_names(global_features)}
    db_desc, query_desc = whitened(read_descriptors(db, [global_features], name2file),
                                   read_descriptors(queries, [global_features], name2file), whiten_reg)
    db_desc, query_desc = (torch.nn.functional.normalize(x, dim=1) for x in (db_desc, query_desc))
    if num_matched is not None:
        non_negative = (query_desc @ db_desc.T >= 0).sum(1)
        few = int((non_negative < min(num_matched, len(db))).sum())
        if few:
            logger.warning("%d of %d queries have fewer than %d views of whitened similarity >= 0: hloc's "
                           "pairs_from_retrieval gives them fewer pairs than ours (whiten=True).", few, len(queries),
                           num_matched)
    with atomic_h5(output, rec, "retrieval descriptors file") as out:
        for names, desc in ((db, db_desc), (queries, query_desc)):
            for name, d in zip(names, desc.numpy()):
                if name not in out.fd:
                    write_group(out.fd, name, {"global_descriptor": np.ascontiguousarray(d, np.float32)})
            out.tick()
    logger.info("Whitened descriptors of %d queries and %d database views (%d-d) in %s.", len(queries), len(db),
                db_desc.shape[1], output)
    return output


def localize(conf: dict, dataset, pairs: Path, vdb: dict, matches: Path, results: Path,
             refine_matcher: dict | str | None = None, overwrite: bool = False) -> Path:
    """Localize the queries of ``pairs`` with VA (the virtual views' 2D-3D from ``vdb['geometry']``), and with
    ``refine_matcher`` (an hloc match_features conf, or one of our conf names) refine each pose (PR); returns the
    results file (visuallocalization.net's format, ``*_logs.json`` beside it)."""
    conf = check_conf(conf)
    dataset = _dataset(dataset, Path(results).parent)
    refiner = None
    if refine_matcher is not None:
        refiner = PoseRefiner(dataset, vdb["features"], conf["checkpoint"],
                              {**copy.deepcopy(conf["refine"]), "matcher": refine_matcher})
    return localize_step.main(getattr(dataset, "root", None), pairs, vdb["features"], matches, results,
                              dataset=dataset, virtual_geometry=vdb["geometry"], refiner=refiner,
                              conf=conf["localize"], overwrite=overwrite)
