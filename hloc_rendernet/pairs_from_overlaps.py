"""Oracle retrieval: each query paired with the database images that see most of it, as an hloc pairs file.

The ground truth of retrieval in our generated datasets is ``query_overlaps.txt`` (``query db overlap`` per line:
the share of the query's pixels the cutout sees; not part of the real InLoc). The row ``Baseline (oracle
retrieval)`` localizes with these pairs and the stock Baseline's matching and PnP: the gap between it and the
Baseline is what retrieval costs the Baseline, the regime the paper's view augmentation is about.

    python -m hloc_rendernet.pairs_from_overlaps --overlaps DIR/query_overlaps.txt --output PAIRS \
        [--num_matched 40] [--min_overlap 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import logger, provenance
from .io import FormatError, text_lines, write_pairs


def read_overlaps(path: Path) -> dict[str, list[tuple[str, float]]]:
    """query_overlaps.txt -> {query: [(db name, overlap), ...] best first (ties by name)}."""
    overlaps: dict[str, list[tuple[str, float]]] = {}
    for n, line, parts in text_lines(path, "overlaps file"):
        if len(parts) != 3:
            raise FormatError(f"{path}:{n}: expected 'query db overlap', got {line!r}")
        try:
            value = float(parts[2])
        except ValueError as e:
            raise FormatError(f"{path}:{n}: overlap is not a number: {line!r}") from e
        if not 0.0 <= value <= 1.0:
            raise FormatError(f"{path}:{n}: overlap {value} is not a share in [0, 1]")
        overlaps.setdefault(parts[0], []).append((parts[1], value))
    for views in overlaps.values():
        views.sort(key=lambda v: (-v[1], v[0]))
    return overlaps


def oracle_pairs(overlaps: dict[str, list[tuple[str, float]]], num_matched: int, query_list=None, db_list=None,
                 min_overlap: float = 0.0) -> list[tuple[str, str]]:
    """The num_matched database images with the largest overlap of each query (query_list order; a query that no
    image sees gets no pair, so localization counts it as failed). db_list: restrict to these database names."""
    allowed = None if db_list is None else set(db_list)
    pairs = []
    for q in (sorted(overlaps) if query_list is None else query_list):
        views = [n for n, v in overlaps.get(q, []) if v >= min_overlap and (allowed is None or n in allowed)]
        pairs += [(q, n) for n in views[:num_matched]]
    return pairs


def record(overlaps: Path, num_matched: int, query_list, db_list, min_overlap: float) -> dict:
    """The provenance record of an oracle pairs file (its sidecar)."""
    return provenance.make_record("pairs_from_overlaps", {"num_matched": num_matched, "min_overlap": min_overlap}, {
        "overlaps": provenance.file_identity(overlaps),
        "queries": None if query_list is None else provenance.names_sha256(query_list),
        "db": None if db_list is None else provenance.names_sha256(db_list)})


def main(overlaps: Path, output: Path, num_matched: int, query_list=None, db_list=None,
         min_overlap: float = 0.0, overwrite: bool = False) -> Path:
    """Write the oracle pairs of every query (of query_list, default all queries of the overlaps file); an
    existing file of the same record is reused, of another refused unless overwrite, not ours always."""
    rec = record(overlaps, num_matched, query_list, db_list, min_overlap)
    if provenance.prepare(output, rec, overwrite, "pairs file") == "reuse":
        logger.info("Reusing the oracle pairs in %s.", output)
        return Path(output)
    table = read_overlaps(overlaps)
    if query_list is not None:
        unknown = [q for q in query_list if q not in table]
        if unknown:
            logger.warning("%d of %d queries have no overlapping database image in %s (e.g. %s): they get no pair.",
                           len(unknown), len(query_list), overlaps, unknown[0])
    pairs = oracle_pairs(table, num_matched, query_list, db_list, min_overlap)
    if not pairs:
        raise ValueError(f"No oracle pair: no query of {overlaps} overlaps any database image")
    write_pairs(output, pairs)
    provenance.write_record(output, rec)
    logger.info("Wrote %d oracle pairs (top %d by overlap) to %s.", len(pairs), num_matched, output)
    return Path(output)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--overlaps", type=Path, required=True, help="query_overlaps.txt of a generated dataset")
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--num_matched", type=int, default=40)
    parser.add_argument("--min_overlap", type=float, default=0.0)
    parser.add_argument("--overwrite", action="store_true", help="replace an oracle pairs file of ours made otherwise")
    args = parser.parse_args()
    main(args.overlaps, args.output, args.num_matched, min_overlap=args.min_overlap, overwrite=args.overwrite)
