"""What the sensor and the encoder do to the image: exposure, shot and read noise, hot pixels, gamma, JPEG.

The radiance image is linear (1.0 = full scale at exposure 0 EV). Shot noise follows the photon count: a pixel at
signal ``s`` (fraction of full scale) with a full-well capacity of ``N`` electrons has std ``sqrt(s / N)``
(Gaussian approximation of Poisson, exact enough above a few electrons); read noise is signal-independent.
"""

from __future__ import annotations

import cv2
import numpy as np


def expose(img: np.ndarray, ev: float) -> np.ndarray:
    """Scale the linear image by ``2**ev`` (ev < 0: under-exposed, > 0: over-exposed, clipped later)."""
    return img * np.float32(2.0**ev)


def shot_and_read_noise(img: np.ndarray, rng: np.random.Generator, full_well: float, read: float) -> np.ndarray:
    """Add photon shot noise (``full_well`` electrons at full scale; 0 = none) and read noise (std ``read``)."""
    var = np.zeros_like(img)
    if full_well > 0:
        var = np.clip(img, 0.0, None) / np.float32(full_well)
    if read > 0:
        var = var + np.float32(read * read)
    return img + np.sqrt(var) * rng.standard_normal(img.shape, dtype=np.float32)


def hot_pixels(img: np.ndarray, rng: np.random.Generator, fraction: float) -> np.ndarray:
    """Set a random ``fraction`` of the pixels to a high stuck value (0.8 to 1.0 of full scale, most saturate)."""
    n = int(rng.binomial(img.size, fraction)) if fraction > 0 else 0
    if n == 0:
        return img
    out = img.copy()
    idx = rng.choice(img.size, size=n, replace=False)
    out.flat[idx] = rng.uniform(0.8, 1.2, n).astype(np.float32)
    return out


def encode_gamma(img: np.ndarray, gamma: float) -> np.ndarray:
    """Display encoding ``v ** (1 / gamma)`` of a clipped image in [0, 1] (gamma 1: linear, as v1)."""
    if gamma == 1.0:
        return img
    # a 4096-entry table: finer than the 8-bit output by 16x, and 20x faster than a per-pixel power
    lut = np.power(np.linspace(0.0, 1.0, 4096, dtype=np.float32), np.float32(1.0 / gamma))
    return lut[(img * 4095.0 + 0.5).astype(np.int32)]


def jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    """Round-trip a uint8 image through JPEG at ``quality`` (1-100): blocking and ringing as in SPEED's files."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - cv2 encodes any uint8 array
        return img
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
