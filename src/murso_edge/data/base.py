"""The one small interface every pose data source implements (SPEED, SPEED+, synthetic).

The trainer, the evaluator and the quantizer's calibration only see this: a sized, indexable collection of
``PoseSample`` with the intrinsics of its images, in the spirit of onnxruntime's ``CalibrationDataReader``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from murso_edge.data.geometry import Camera


@dataclass
class PoseSample:
    """One image and its label. ``q``/``t`` are None for unlabelled (test) entries."""

    name: str
    image: np.ndarray  # uint8, (H, W) grayscale or (H, W, 3)
    q: np.ndarray | None
    t: np.ndarray | None


class PoseDataset(Protocol):
    camera: Camera

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> PoseSample: ...
