"""The one rule for confs: defaults updated by overrides, unknown keys refused with where they came from.

Every step's ``default_conf`` (hloc's habit: plain dicts) and every YAML in ``confs/`` go through
:func:`merge_conf`, so that a misspelt key is an error that names the conf and the known keys, never a value
silently ignored.
"""

from __future__ import annotations

import copy
from typing import Iterable, Optional


def merge_conf(defaults: dict, overrides: Optional[dict], where: str, open_sections: Iterable[str] = (),
               whole: Iterable[str] = ()) -> dict:
    """A deep copy of ``defaults`` updated by ``overrides``.

    A key of ``overrides`` that ``defaults`` lacks raises ValueError naming ``where`` (e.g. ``"train.data"``) and
    the known keys. A section (a dict value) of ``defaults`` is merged key by key, recursively, unless it is
    empty (any dict is then taken as it is) or named in ``whole`` (replaced as a whole: e.g. another model's
    conf); a section named in ``open_sections`` is merged but takes keys of its own (a teacher's conf, whose
    keys are the model's), at every depth below it.
    """
    if overrides is None:
        return copy.deepcopy(defaults)
    if not isinstance(overrides, dict):
        raise ValueError(f"{where}: expected a mapping of conf keys, got {type(overrides).__name__}")
    return _merge(defaults, overrides, where, set(open_sections), set(whole), strict=True)


def _merge(defaults: dict, overrides: dict, where: str, open_sections: set, whole: set, strict: bool) -> dict:
    unknown = set(overrides) - set(defaults)
    if strict and unknown:
        raise ValueError(f"{where}: unknown conf keys {sorted(unknown)} (known: {sorted(defaults)})")
    out = copy.deepcopy(defaults)
    for key, value in overrides.items():
        base = defaults.get(key)
        if isinstance(base, dict) and base and isinstance(value, dict) and key not in whole:
            out[key] = _merge(base, value, f"{where}.{key}", open_sections, whole,
                              strict=strict and key not in open_sections)
        else:
            out[key] = copy.deepcopy(value)
    return out
