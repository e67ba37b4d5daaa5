"""Image -> network input, the same in training, evaluation, calibration and on the board."""

from __future__ import annotations

import cv2
import numpy as np

from murso_edge.model.checkpoint import Preprocessing


def to_input(image: np.ndarray, pre: Preprocessing) -> np.ndarray:
    """uint8 grayscale (H, W) or RGB (H, W, 3) image -> float32 (3, h, w) normalised tensor data."""
    if image.shape[:2] != (pre.input_height, pre.input_width):
        interp = cv2.INTER_AREA if image.shape[1] > pre.input_width else cv2.INTER_LINEAR
        image = cv2.resize(image, (pre.input_width, pre.input_height), interpolation=interp)
    x = image.astype(np.float32) * (1.0 / 255.0)
    x = np.repeat(x[None], 3, axis=0) if x.ndim == 2 else np.ascontiguousarray(x.transpose(2, 0, 1))
    mean = np.asarray(pre.mean, np.float32)[:, None, None]
    std = np.asarray(pre.std, np.float32)[:, None, None]
    return (x - mean) / std
