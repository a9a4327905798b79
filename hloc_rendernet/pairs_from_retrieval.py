"""Retrieval pairs from global descriptors (hloc's ``pairs_from_retrieval``).

Each query is paired with its ``num_matched`` most similar database images by cosine similarity of
``global_descriptor``, never with itself and, as in hloc, never below ``min_score`` (0). Output: a
pairs text file, ``query db`` per line, best first for each query.

View augmentation (the RenderNet paper): real and virtual views are ranked together (give both as the
database: ``db_list`` = real + ``virtual/...`` names, both in the same global-feats.h5), with
``whiten=True``: a PCA whitening is learned on all database descriptors (real and virtual) and applied to
queries and database before the cosine similarity (the global teachers' :func:`fit_pca_whitening`), so that neither kind
dominates the ranking by a shift of its mean or a few strong directions.

``augment`` (:func:`augment`): the *augmented* retrieval of view augmentation, the other reading of the paper:
each query keeps its real-only top k (the Baseline's pairs) and gains the virtual views of the joint ranking, so
that a virtual view can add correspondences but never push a real view out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from . import logger, provenance
from .extract_features import parse_image_list
from .io import VIRTUAL_PREFIX, list_h5_names, open_h5, parse_pairs
from .teachers.global_descriptors import fit_pca_whitening


def parse_names(prefix, names, names_all: list[str], what: str) -> list[str]:
    """Names by prefix (str or several), by list / list file, or all of names_all."""
    if prefix is not None:
        prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        selected = [n for n in names_all if n.startswith(prefix)]
        if not selected:
            raise ValueError(f"No {what} name starts with {prefix}")
        return selected
    if names is not None:
        return parse_image_list(names)
    return list(names_all)


def read_descriptors(names: list[str], paths: list[Path], name2file: dict[str, int]) -> torch.Tensor:
    """Global descriptors (len(names), D) float32 read from the file holding each name."""
    missing = [n for n in names if n not in name2file]
    if missing:
        raise KeyError(f"{len(missing)} name(s) have no global descriptor in {[str(p) for p in paths]}, "
                       f"e.g. {missing[0]!r}")
    desc = [None] * len(names)
    for f, path in enumerate(paths):
        idx = [i for i, n in enumerate(names) if name2file[n] == f]
        if idx:
            with open_h5(path, what="global features file") as fd:
                for i in idx:
                    if "global_descriptor" not in fd[names[i]]:
                        raise KeyError(f"{path}: group {names[i]!r} has no 'global_descriptor'")
                    desc[i] = fd[names[i]]["global_descriptor"][()]
    dims = {d.shape for d in desc}
    if len(dims) > 1:
        raise ValueError(f"Global descriptors of different shapes {sorted(dims)} in {[str(p) for p in paths]}")
    return torch.from_numpy(np.stack(desc).astype(np.float32))


def apply_whitening(x: torch.Tensor, mean: np.ndarray, projection: np.ndarray) -> torch.Tensor:
    """(N, D) -> (N, d) with projection (d, D) of :func:`fit_pca_whitening`, L2-normalised."""
    y = (x.double() - torch.from_numpy(mean)) @ torch.from_numpy(projection).T
    return torch.nn.functional.normalize(y, dim=1).float()


def whitened(db_desc: torch.Tensor, query_desc: torch.Tensor, reg: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """(database (N, d), queries (Q, d)): both whitened by a PCA learned on the database descriptors (N, D) and
    L2-normalised (:func:`apply_whitening`); ``main`` with ``whiten`` ranks by the cosine of these."""
    mean, projection, _ = fit_pca_whitening(db_desc.numpy(), dim=None, reg=reg)
    logger.info("Whitening learned on %d database descriptors (%d -> %d dims).", len(db_desc), db_desc.shape[1],
                projection.shape[0])
    return apply_whitening(db_desc, mean, projection), apply_whitening(query_desc, mean, projection)


def top_pairs(sim: torch.Tensor, invalid: torch.Tensor, k: int, min_score: float | None = 0.0):
    """Indices (i, j) of the k best valid columns j of each row i of sim (Q, N), best first."""
    sim = sim.masked_fill(invalid, float("-inf"))
    if min_score is not None:
        sim = sim.masked_fill(sim < min_score, float("-inf"))
    values, idx = sim.topk(min(k, sim.shape[1]), dim=1)
    rows, cols = torch.nonzero(values.isfinite(), as_tuple=True)
    return list(zip(rows.tolist(), idx[rows, cols].tolist()))


def record(descriptors: Path, db_paths: list[Path], query_names: list[str], db_names: list[str], num_matched: int,
           min_score, whiten: bool, whiten_reg: float) -> dict:
    """The provenance record of a pairs file (a sidecar: pairs files take no comment): the conf, the names ranked
    and the global descriptors' identities."""
    return provenance.make_record(
        "pairs_from_retrieval", {"num_matched": num_matched, "min_score": min_score, "whiten": whiten,
                                 "whiten_reg": whiten_reg if whiten else None},
        {"descriptors": provenance.file_identity(descriptors),
         "db_descriptors": [provenance.file_identity(p) for p in db_paths],
         "queries": {"names": provenance.names_sha256(query_names), "count": len(query_names)},
         "db": {"names": provenance.names_sha256(db_names), "count": len(db_names)}})


def pairs_text(pairs: list[tuple[str, str]]) -> str:
    return "".join(f"{a} {b}\n" for a, b in pairs)


def main(descriptors: Path, output: Path, num_matched: int, query_prefix=None, query_list=None,
         db_prefix=None, db_list=None, db_descriptors=None, min_score: float | None = 0.0,
         whiten: bool = False, whiten_reg: float = 0.1, overwrite: bool = False) -> Path:
    """Write the retrieval pairs of the queries (in ``descriptors``) against the database
    (in ``db_descriptors``: one file or several, default ``descriptors``) to output.

    whiten: learn a PCA whitening on all database descriptors and rank in the whitened space (view
    augmentation: real and virtual views together); ``whiten_reg`` shrinks it (adds that fraction of the mean
    eigenvalue before whitening, so that directions of little variance are not blown up). Whitened descriptors
    are centred, so their cosines are negative as often as not: ``min_score`` is then not applied.

    An existing output of the same provenance record (:func:`record`) is reused; one of another record is refused
    unless overwrite; a file without our record (a hand-made pairs file) is never replaced."""
    logger.info("Extracting image pairs from a retrieval database.")
    if db_descriptors is None:
        db_descriptors = descriptors
    db_paths = [Path(db_descriptors)] if isinstance(db_descriptors, (str, Path)) else [Path(p) for p in db_descriptors]
    name2db = {n: i for i, p in enumerate(db_paths) for n in list_h5_names(p)}
    query_names_h5 = list_h5_names(descriptors)

    db_names = parse_names(db_prefix, db_list, list(name2db), "database")
    if not db_names:
        raise ValueError("Could not find any database image.")
    query_names = parse_names(query_prefix, query_list, query_names_h5, "query")
    if not query_names:
        raise ValueError("Could not find any query image.")

    rec = record(descriptors, db_paths, query_names, db_names, num_matched, min_score, whiten, whiten_reg)
    if provenance.prepare(output, rec, overwrite, "pairs file") == "reuse":
        logger.info("Reusing %s: made from the same descriptors and conf.", output)
        return Path(output)
    db_desc = read_descriptors(db_names, db_paths, name2db)
    query_desc = read_descriptors(query_names, [Path(descriptors)], {n: 0 for n in query_names_h5})
    if whiten:
        db_desc, query_desc = whitened(db_desc, query_desc, whiten_reg)
        min_score = None
    sim = torch.nn.functional.normalize(query_desc, dim=1) @ torch.nn.functional.normalize(db_desc, dim=1).T
    self_pair = torch.from_numpy(np.array(query_names)[:, None] == np.array(db_names)[None])
    pairs = [(query_names[i], db_names[j]) for i, j in top_pairs(sim, self_pair, num_matched, min_score)]
    logger.info(f"Found {len(pairs)} pairs.")
    provenance.write_text(output, pairs_text(pairs), rec)
    return Path(output)


def augmented_pairs(real: list[tuple[str, str]], joint: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """Each query's real pairs (in their order), then the virtual views of its joint pairs (in theirs); queries in
    the order they first appear in ``real``, then those of ``joint`` only."""
    by_query: dict[str, list[str]] = {}
    for q, r in real:
        by_query.setdefault(q, []).append(r)
    for q, r in joint:
        if r.startswith(VIRTUAL_PREFIX):
            views = by_query.setdefault(q, [])
            if r not in views:
                views.append(r)
    return [(q, r) for q, views in by_query.items() for r in views]


def augment(real_pairs: Path, joint_pairs: Path, output: Path, overwrite: bool = False) -> Path:
    """Write the augmented retrieval (:func:`augmented_pairs`) of two pairs files of ours to output."""
    rec = provenance.make_record("pairs_from_retrieval.augment", {"rule": "real top-k + virtual views of joint"},
                                 {"real_pairs": provenance.file_identity(real_pairs),
                                  "joint_pairs": provenance.file_identity(joint_pairs)})
    if provenance.prepare(output, rec, overwrite, "pairs file") == "reuse":
        logger.info("Reusing %s: augmented from the same pairs.", output)
        return Path(output)
    real, joint = parse_pairs(real_pairs), parse_pairs(joint_pairs)
    if any(r.startswith(VIRTUAL_PREFIX) for _, r in real):
        raise ValueError(f"{real_pairs}: the real-only pairs hold virtual views; pass the Baseline's pairs file")
    pairs = augmented_pairs(real, joint)
    logger.info("Augmented %d real pairs with %d virtual ones.", len(real), len(pairs) - len(real))
    provenance.write_text(output, pairs_text(pairs), rec)
    return Path(output)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--descriptors", type=Path, required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--num_matched", type=int, required=True)
    parser.add_argument("--query_prefix", type=str, nargs="+")
    parser.add_argument("--query_list", type=Path)
    parser.add_argument("--db_prefix", type=str, nargs="+")
    parser.add_argument("--db_list", type=Path)
    parser.add_argument("--db_descriptors", type=Path, nargs="+")
    parser.add_argument("--whiten", action="store_true", help="PCA-whiten with all database descriptors first")
    parser.add_argument("--whiten_reg", type=float, default=0.1)
    parser.add_argument("--overwrite", action="store_true", help="replace an output of ours made otherwise")
    args = parser.parse_args()
    main(**args.__dict__)
