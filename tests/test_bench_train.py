"""bench_train --loop: the training loop without / with a cold / with a warm teacher cache, and the pair repeats."""

import json

import pytest
import yaml

from bench import bench_train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.slow
def test_loop_times_the_three_settings_and_they_train_the_same_parameters(tiny, tmp_path):
    conf = tmp_path / "small.yaml"
    conf.write_text(yaml.safe_dump({"data": {"image_size": [160, 120], "val_split": "frames", "frame_window": 4},
                                    "teachers": {"local": {"max_keypoints": 256}},
                                    "train": {"epochs": 3, "pairs_per_epoch": 4, "batch_size": 2, "val_pairs": 2}}))
    result = bench_train.loop(tiny, conf, rounds=1, stages=("pretrain",), work=tmp_path / "work", repeats=True,
                              json_path=tmp_path / "loop.json")
    rows = {row["setting"]: row for row in result["rows"]}
    assert set(rows) == set(bench_train.SETTINGS) and all(row["steps"] == 2 for row in rows.values())  # one epoch
    assert all(r["same_parameters"] for r in result["ratios"])
    assert rows["warm"]["frames"] == rows["cold"]["frames"] > 0  # the same frames, loaded instead of computed
    rep = result["repeats"]["pretrain"]
    assert rep["pairs"] == 3 * 4 and rep["epochs"] == 3 and 0 <= rep["exact_repeats"] <= rep["set_repeats"]
    assert "| pretrain | warm |" in bench_train.loop_table(result)
    assert json.loads((tmp_path / "loop.json").read_text())["rows"] == result["rows"]
    assert not list((tmp_path / "work").glob("run-*")) and not list((tmp_path / "work").glob("cache-*"))
