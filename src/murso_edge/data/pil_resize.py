"""Pillow's ``Image.resize(size, Image.BILINEAR)`` in pure numpy, bit-exact for 8-bit images.

Why this exists: the authors of Mobile-URSONet feed their network with torchvision ``Resize((384, 240))`` applied to
a PIL image, which is ``PIL.Image.resize((240, 384), BILINEAR)``. Pillow's BILINEAR is not OpenCV's: when shrinking it
widens the triangle filter by the scale factor (an antialiasing filter whose support covers ``scale`` input pixels
each side), it resamples separably (horizontal pass, 8-bit rounding, vertical pass) and it does so in 22-bit fixed
point. A checkpoint trained on those pixels should be fed the same pixels, also on a board that has neither Pillow nor
torch, so this file depends on numpy only and imports nothing from murso_edge: it can be copied next to the bundle's
``run.py`` as is.

What is reproduced (Pillow ``src/libImaging/Resample.c``, unchanged in substance since Pillow 4.x):

* ``precompute_coeffs``: for output pixel ``i``, centre ``c = (i + 0.5) * in/out``; support ``s = max(in/out, 1)``;
  taps ``j`` from ``int(c - s + 0.5)`` to ``int(c + s + 0.5)`` (clamped to the image), weight
  ``tri((j - c + 0.5) / max(in/out, 1))``, normalised by their sequential sum, all in float64 as in C;
* ``normalize_coeffs_8bpc``: weights to integers ``round_half_away(w * 2**22)``;
* the 8-bit passes: ``acc = 2**21 + sum(pixel * weight)`` in int32, result ``clip(acc >> 22, 0, 255)``; the horizontal
  pass runs first (only over the rows the vertical pass reads) and its uint8 output feeds the vertical pass; a pass
  whose size does not change is skipped, and an unchanged size is a copy;
* the 32-bit float passes (Pillow mode ``"F"``): the same float64 weights, float64 accumulation in tap order, float32
  storage between and after the passes (:func:`pil_resize_float`).

The accumulation is vectorised as one loop over filter taps (at most ``2 * ceil(scale) + 1``, 17 for 1920 -> 240),
each step a gather and a multiply-add over the whole image: integer arithmetic identical to Pillow's, so the uint8
result is identical, and no BLAS is needed on the board.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bilinear_coeffs", "pil_resize", "pil_resize_float"]

PRECISION_BITS = 32 - 8 - 2  # Pillow: 8 bits of result, 2 bits of headroom for filters with negative lobes
_HALF = 1 << (PRECISION_BITS - 1)


def bilinear_coeffs(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pillow's BILINEAR resampling weights for one axis (``precompute_coeffs`` with box ``(0, in_size)``).

    Returns ``(index, weight)``, both ``(out_size, ksize)``: output pixel ``i`` is
    ``sum_k weight[i, k] * input[index[i, k]]``. Weights are float64 and sum to 1 per row; taps past a row's window
    have weight 0 and an index clamped into the image, so they may be gathered without effect.

    The float operations follow the C source one for one (same order, float64, truncating ``(int)`` casts, sequential
    normalising sum) because the integer weights are obtained by rounding ``w * 2**22``: a last-bit difference in
    ``w`` could flip a rounding and with it an output pixel.
    """
    if in_size < 1 or out_size < 1:
        raise ValueError(f"sizes must be positive, got in={in_size}, out={out_size}")
    scale = float(in_size) / out_size
    filterscale = max(scale, 1.0)
    support = 1.0 * filterscale  # BILINEAR support is 1.0 input pixel, widened when shrinking
    ksize = int(np.ceil(support)) * 2 + 1
    center = (np.arange(out_size, dtype=np.float64) + 0.5) * scale
    xmin = np.maximum(np.trunc(center - support + 0.5).astype(np.int64), 0)
    xmax = np.minimum(np.trunc(center + support + 0.5).astype(np.int64), in_size)
    count = xmax - xmin
    taps = np.arange(ksize, dtype=np.int64)
    pos = xmin[:, None] + taps[None, :]
    arg = ((pos.astype(np.float64) - center[:, None]) + 0.5) * (1.0 / filterscale)
    w = np.where(np.abs(arg) < 1.0, 1.0 - np.abs(arg), 0.0)
    w[taps[None, :] >= count[:, None]] = 0.0
    ww = np.cumsum(w, axis=1)[:, -1]  # cumsum adds left to right, as the C loop does (np.sum would pair up)
    nz = ww != 0.0
    w[nz] /= ww[nz, None]
    index = np.minimum(pos, in_size - 1)
    return index, w


def _fixed_point(w: np.ndarray) -> np.ndarray:
    """``normalize_coeffs_8bpc``: float weights -> int32 with 22 fractional bits, rounded half away from zero."""
    scaled = w * float(1 << PRECISION_BITS)
    return np.trunc(np.where(scaled < 0, scaled - 0.5, scaled + 0.5)).astype(np.int32)


def _check_size(image: np.ndarray, size: tuple[int, int]) -> tuple[int, int]:
    if image.ndim not in (2, 3):
        raise ValueError(f"expected an (H, W) or (H, W, C) image, got shape {image.shape}")
    out_w, out_h = (int(v) for v in size)
    if out_w < 1 or out_h < 1:
        raise ValueError(f"output size must be positive, got {size}")
    return out_w, out_h


