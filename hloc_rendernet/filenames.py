"""The names of the files the steps and pipelines write beside each other, in one place (hloc's InLoc naming where
hloc has one)::

    OUT/pairs-query-{global}{k}.txt                           retrieval pairs (hloc: pairs-query-netvlad40.txt)
    OUT/pairs-query-oracle{k}.txt                             the oracle retrieval's pairs (generated datasets)
    OUT/virtual/{row}/pairs-query-va-{global}{k}.txt          VA's retrieval over real + virtual views
    OUT/virtual/{row}/pairs-query-va-augment-{global}{k}.txt  VA's augmented retrieval
    OUT/matches-{local}-{matcher}_{pairs stem}.h5             matches (hloc's match_features naming)
    OUT/InLoc_hloc-rendernet_{local}_{matcher}_{global}{k}_{row slug}.txt   results (hloc: InLoc_hloc_...txt)
    {results}_logs.json, {results}_logs.pkl                   the logs of a results file (hloc: _logs.pkl)
    {global features stem}-model.npz                          the global model fitted for a global-feats file
    points3d-{features stem}.h5                               the database points of a features file

The local and global features files are named by their confs' ``output`` (hloc's rule).
"""

from __future__ import annotations

from pathlib import Path

RESULTS_PREFIX = "InLoc_hloc-rendernet"
POINTS_PREFIX = "points3d-"
PAIRS_KINDS = {"retrieval": "", "va": "va-", "va-augment": "va-augment-"}


def pairs(folder: Path, global_: str, num_retrieved: int, kind: str = "retrieval") -> Path:
    """Retrieval pairs of ``kind`` (retrieval: the baseline's; va, va-augment: a VA row's) in ``folder``."""
    if kind not in PAIRS_KINDS:
        raise ValueError(f"pairs kind must be one of {sorted(PAIRS_KINDS)}, not {kind!r}")
    return Path(folder) / f"pairs-query-{PAIRS_KINDS[kind]}{global_}{num_retrieved}.txt"


def oracle_pairs(folder: Path, num_retrieved: int) -> Path:
    return Path(folder) / f"pairs-query-oracle{num_retrieved}.txt"


def matches(folder: Path, local: str, matcher: str, pairs_path: Path) -> Path:
    return Path(folder) / f"matches-{local}-{matcher}_{Path(pairs_path).stem}.h5"


def results(folder: Path, local: str, matcher: str, global_: str, num_retrieved: int, row_slug: str) -> Path:
    return Path(folder) / f"{RESULTS_PREFIX}_{local}_{matcher}_{global_}{num_retrieved}_{row_slug}.txt"


def logs(results_path: Path, suffix: str = "json") -> Path:
    """The logs of a results file: ``{results}_logs.json`` (ours), ``_logs.pkl`` (localize_inloc's)."""
    return Path(f"{results_path}_logs.{suffix}")


def global_model(global_features: Path) -> Path:
    """The global model fitted for a global-feats file: ``<its stem>-model.npz`` beside it."""
    return Path(global_features).with_name(Path(global_features).stem + "-model.npz")


def points3d(features: Path) -> Path:
    """The database points file of a features file: ``points3d-<features stem>.h5`` beside it."""
    features = Path(features)
    return features.with_name(f"{POINTS_PREFIX}{features.stem}.h5")
