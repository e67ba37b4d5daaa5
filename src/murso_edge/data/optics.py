"""What the lens does to the light before the sensor: bloom, lens flare, defocus and motion blur.

All sizes are fractions of the image width, so a scene looks the same at 192x120 and at 1920x1200 (v1's
``blur_sigma_max`` is in output pixels and stays so, for compatibility).
"""

from __future__ import annotations

import cv2
import numpy as np


def bloom(img: np.ndarray, strength: float, threshold: float, sigma_frac: float) -> np.ndarray:
    """Glare around bright areas: what exceeds ``threshold`` is spread by a wide Gaussian and added back."""
    bright = np.clip(img - threshold, 0.0, None)
    if not bright.any():
        return img
    sigma = max(0.5, sigma_frac * img.shape[1])
    return img + strength * cv2.GaussianBlur(bright, (0, 0), sigma)


def flare(img: np.ndarray, rng: np.random.Generator, source: tuple[float, float], strength: float) -> np.ndarray:
    """Lens flare from a bright source at pixel ``source`` (may be outside the frame): ghosts and a streak.

    Ghosts are soft discs of random size on the line from the source through the image centre, as internal
    reflections between lens elements place them; the streak is a thin line through the source.
    """
    h, w = img.shape
    layer = np.zeros((h, w), np.float32)
    cx, cy = w / 2.0, h / 2.0
    sx, sy = source
    for _ in range(int(rng.integers(3, 7))):
        k = rng.uniform(-1.2, 1.6)  # position along source -> centre -> mirror image
        gx, gy = sx + (cx - sx) * (1 + k), sy + (cy - sy) * (1 + k)
        radius = max(1, int(rng.uniform(0.01, 0.08) * w))
        cv2.circle(layer, (int(round(gx)), int(round(gy))), radius, float(rng.uniform(0.1, 0.5)), -1, cv2.LINE_AA)
    ang = rng.uniform(0, np.pi)
    dx, dy = np.cos(ang) * 2 * w, np.sin(ang) * 2 * w
    p0, p1 = (int(sx - dx), int(sy - dy)), (int(sx + dx), int(sy + dy))
    cv2.line(layer, p0, p1, float(rng.uniform(0.2, 0.6)), max(1, w // 200), cv2.LINE_AA)
    layer = cv2.GaussianBlur(layer, (0, 0), max(0.7, 0.004 * w))
    if 0 <= sx < w and 0 <= sy < h:  # the source itself in the frame: a bright core
        cv2.circle(layer, (int(sx), int(sy)), max(1, int(0.02 * w)), 1.5, -1, cv2.LINE_AA)
    return img + strength * layer


def defocus(img: np.ndarray, radius_px: float) -> np.ndarray:
    """Out-of-focus blur: convolution with a uniform disc (the aperture's image)."""
    r = int(np.ceil(radius_px))
    if radius_px < 0.5:
        return img
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    kernel = (xx * xx + yy * yy <= radius_px * radius_px).astype(np.float32)
    return cv2.filter2D(img, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def motion(img: np.ndarray, length_px: float, angle: float) -> np.ndarray:
    """Linear motion blur: convolution with a line of ``length_px`` pixels at ``angle`` (radians)."""
    if length_px < 1.0:
        return img
    n = int(np.ceil(length_px)) | 1
    kernel = np.zeros((n, n), np.float32)
    c = (n - 1) / 2.0
    dx, dy = np.cos(angle) * length_px / 2, np.sin(angle) * length_px / 2
    cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
    return cv2.filter2D(img, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)
