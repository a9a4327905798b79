"""bench_backends on the tiny preset: our steps, hloc's with our matcher model registered, and hloc's with its own
matcher model (what a stock hloc script runs), timed on the same pairs and compared match for match."""

import pytest

from test_hloc_plugin import HLOC_REASON


def test_three_variants_timed_and_hlocs_own_nn_gives_our_matches(tiny, tiny_baseline_of, tmp_path):
    pytest.importorskip("hloc", reason=HLOC_REASON)
    from bench import bench_backends as BB
    outputs, _ = tiny_baseline_of("own")
    res = BB.run(outputs, tiny, num_queries=1, threads=1, scratch=tmp_path / "scratch")
    assert res["variants"] == {"own": {"backend": "own", "matcher": "NN-mutual"},
                               "hloc": {"backend": "hloc", "matcher": "NN-mutual"},
                               "hloc-matcher": {"backend": "hloc", "matcher": "hloc:NN-mutual"}}
    for v in ("hloc", "hloc-matcher"):
        r = res[v]
        assert r["pairs"] == 2 * res["retrieved"] and r["compared"] == 2 and r["ratio_over_own"] > 0, (v, r)
    assert res["hloc"]["same_matches"] == res["hloc"]["pairs"] and res["hloc"]["ours_not_theirs"] == 0
    # hloc's nearest_neighbor takes the float16-stored descriptors as they are, ours renormalises them: a few
    # near-tied nearest neighbours differ (5 of 745 matches here), no more
    own_nn = res["hloc-matcher"]
    assert own_nn["our_matches"] > 100 and own_nn["ours_not_theirs"] <= 0.02 * own_nn["our_matches"], own_nn
    assert res["ratio_hloc_over_own"] == res["hloc"]["ratio_over_own"]
    text = BB.table(res)
    assert "hloc, hloc's own matcher model | `hloc:NN-mutual`" in text and f"{2 * res['retrieved']} / " in text
