"""Periodic fractal noise fields: the raw material of the renderer's foil, Earth and cloud textures.

Spectral synthesis (white noise shaped by ``1 / f^beta`` in the Fourier domain) gives fields that tile seamlessly
in both directions, so a texture can be sampled with wrap-around at any offset, scale and rotation. Fields are
generated once per process from fixed seeds (a pool) and reused: rendering an image then costs a lookup, not an
FFT, and the pool being a pure function of its seed keeps every image a pure function of ``(seed, index)``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

POOL_SEED = 20251216  # fixed: the texture pool is part of the renderer's definition, not of a split


def fractal_noise(rng: np.random.Generator, height: int, width: int, beta: float) -> np.ndarray:
    """A periodic field (height, width) with power spectrum ~ 1/f^beta, scaled to zero mean and unit std."""
    white = rng.normal(size=(height, width))
    fy = np.fft.fftfreq(height)[:, None]
    fx = np.fft.rfftfreq(width)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    spectrum = np.fft.rfft2(white) / f ** (beta / 2.0)
    spectrum[0, 0] = 0.0
    field = np.fft.irfft2(spectrum, s=(height, width))
    return ((field - field.mean()) / (field.std() + 1e-12)).astype(np.float32)


@lru_cache(maxsize=64)
def pooled_noise(kind: str, variant: int, height: int, width: int, beta: float) -> np.ndarray:
    """Field ``variant`` of the pool for ``kind`` (read-only: shared between images)."""
    rng = np.random.default_rng([POOL_SEED, sum(map(ord, kind)), variant, height, width, int(beta * 100)])
    field = fractal_noise(rng, height, width, beta)
    field.setflags(write=False)
    return field
