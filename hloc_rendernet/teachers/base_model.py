"""A tiny model interface with the shape of hloc's ``BaseModel``.

A model declares ``default_conf`` (merged under the conf it is built with) and
``required_inputs`` (keys that ``forward`` checks before calling ``_forward``), and implements
``_init(conf)`` and ``_forward(data) -> dict``.
"""

from __future__ import annotations

from abc import ABCMeta, abstractmethod

from torch import nn

from ..conf import merge_conf


class BaseModel(nn.Module, metaclass=ABCMeta):
    default_conf: dict = {}
    required_inputs: list = []

    def __init__(self, conf: dict | None = None):
        super().__init__()
        named = {k: v for k, v in (conf or {}).items() if k != "name"}  # hloc's confs name their model
        self.conf = conf = {**merge_conf(self.default_conf, named, type(self).__name__),
                            **({"name": conf["name"]} if conf and "name" in conf else {})}
        self.required_inputs = list(self.required_inputs)
        self._init(conf)

    def forward(self, data: dict) -> dict:
        missing = [k for k in self.required_inputs if k not in data]
        if missing:
            raise KeyError(f"{type(self).__name__} is missing inputs {missing} (got {sorted(data)})")
        return self._forward(data)

    @abstractmethod
    def _init(self, conf: dict):
        """Build the model from the merged conf."""

    @abstractmethod
    def _forward(self, data: dict) -> dict:
        """Run the model on a checked input dict."""
