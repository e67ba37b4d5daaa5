"""Image -> network input, the same in training, evaluation, calibration and on the board.

The implementation lives in the torch-free board runtime (``murso_edge.board.runtime.preprocess``), which is
copied into deploy bundles: one function, so what the board feeds the network is what the model was trained on.
"""

from __future__ import annotations

import numpy as np

from murso_edge.board.runtime import preprocess
from murso_edge.data.pil_resize import pil_resize
from murso_edge.model.checkpoint import Preprocessing


def to_input(image: np.ndarray, pre: Preprocessing) -> np.ndarray:
    """uint8 grayscale (H, W) or RGB (H, W, 3) image -> float32 (3, h, w) normalised tensor data."""
    return preprocess(image, pre.input_width, pre.input_height, pre.mean, pre.std, pre.resize, pil_resize)
