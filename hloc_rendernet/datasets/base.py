"""The view record every dataset reader returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np


@dataclass
class View:
    """One posed image.

    name: image path relative to the dataset root (the key in hloc's files).
    image_path: absolute path of the image file.
    camera: COLMAP camera dict (see geometry.py).
    cam_from_world: 4 x 4 pose.
    xyz_loader: returns per-pixel world XYZ (H, W, 3) float, NaN where unknown; None if
        the dataset has no geometry for this view (queries).
    """

    name: str
    image_path: Path
    camera: dict
    cam_from_world: Optional[np.ndarray]
    xyz_loader: Optional[Callable[[], np.ndarray]] = field(default=None, repr=False)

    def world_xyz(self) -> np.ndarray:
        """Per-pixel world coordinates (H, W, 3), NaN where missing; read on demand."""
        if self.xyz_loader is None:
            raise ValueError(f"View {self.name} has no per-pixel 3D.")
        return self.xyz_loader()
