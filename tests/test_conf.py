"""The one conf merger: defaults updated by overrides, unknown keys refused with where they came from."""

import pytest

from hloc_rendernet.conf import merge_conf

DEFAULTS = {"a": 1, "section": {"x": 1, "y": {"z": 2}}, "free": {}, "teacher": {"name": "xfeat", "k": 4},
            "model": {"name": "m", "dim": 8}}


def test_merge_is_deep_and_copies():
    out = merge_conf(DEFAULTS, {"section": {"y": {"z": 3}}, "free": {"anything": 1}}, "conf")
    assert out["section"] == {"x": 1, "y": {"z": 3}} and out["free"] == {"anything": 1} and out["a"] == 1
    out["section"]["x"] = 5
    assert DEFAULTS["section"]["x"] == 1  # the defaults are never changed
    assert merge_conf(DEFAULTS, None, "conf") == DEFAULTS


@pytest.mark.parametrize("overrides, message", [({"b": 1}, r"conf: unknown conf keys \['b'\]"),
                                                ({"section": {"w": 1}}, r"conf.section: unknown conf keys \['w'\]"),
                                                ({"section": {"y": {"q": 1}}},
                                                 r"conf.section.y: unknown conf keys \['q'\]")])
def test_unknown_keys_name_where(overrides, message):
    with pytest.raises(ValueError, match=message):
        merge_conf(DEFAULTS, overrides, "conf")


def test_whole_and_open_sections():
    assert merge_conf(DEFAULTS, {"teacher": {"name": "sp"}}, "c", whole=("teacher",))["teacher"] == {"name": "sp"}
    out = merge_conf(DEFAULTS, {"model": {"dim": 4, "own_key": 1}}, "c", open_sections=("model",))
    assert out["model"] == {"name": "m", "dim": 4, "own_key": 1}
    with pytest.raises(ValueError, match=r"c.model: unknown conf keys \['own_key'\]"):
        merge_conf(DEFAULTS, {"model": {"own_key": 1}}, "c")
    with pytest.raises(ValueError, match="expected a mapping"):
        merge_conf(DEFAULTS, ["a"], "c")
