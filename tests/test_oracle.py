"""Oracle retrieval from query_overlaps.txt."""

import pytest

from hloc_rendernet import pairs_from_overlaps
from hloc_rendernet.io import FormatError, parse_retrieval


def test_oracle_pairs_are_the_most_overlapping_views(tiny, tmp_path):
    data = tiny
    table = pairs_from_overlaps.read_overlaps(data / "query_overlaps.txt")
    out = pairs_from_overlaps.main(data / "query_overlaps.txt", tmp_path / "pairs.txt", 3)
    retrieved = parse_retrieval(out)
    assert set(retrieved) == set(table)
    for q, names in retrieved.items():
        values = dict(table[q])
        assert len(names) == min(3, len(table[q]))
        best = sorted(values.values(), reverse=True)[:3]
        assert [values[n] for n in names] == best
    # a database restriction and an overlap floor
    only = sorted({n for views in table.values() for n, _ in views})[:5]
    pairs = pairs_from_overlaps.oracle_pairs(table, 40, db_list=only, min_overlap=0.2)
    assert all(r in only and dict(table[q])[r] >= 0.2 for q, r in pairs)


@pytest.mark.parametrize("line, message", [("q db", "expected 'query db overlap'"),
                                           ("q db x", "not a number"), ("q db 1.5", r"not a share")])
def test_bad_overlaps_file(tmp_path, line, message):
    path = tmp_path / "query_overlaps.txt"
    path.write_text(f"q db0 0.5\n{line}\n")
    with pytest.raises(FormatError, match=rf"query_overlaps.txt:2: .*{message}"):
        pairs_from_overlaps.read_overlaps(path)
