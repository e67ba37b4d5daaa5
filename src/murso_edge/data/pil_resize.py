"""Pillow's ``Image.resize(size, Image.BILINEAR)`` in pure numpy, bit-exact for 8-bit images.

Why this exists: the authors of Mobile-URSONet feed their network with torchvision ``Resize((384, 240))`` applied to
a PIL image, which is ``PIL.Image.resize((240, 384), BILINEAR)``. Pillow's BILINEAR is not OpenCV's: when shrinking it
widens the triangle filter by the scale factor (an antialiasing filter whose support covers ``scale`` input pixels
each side), it resamples separably (horizontal pass, 8-bit rounding, vertical pass) and it does so in 22-bit fixed
point. A checkpoint trained on those pixels should be fed the same pixels, also on a board that has neither Pillow nor
torch, so this file depends on numpy only and imports nothing from murso_edge: it can be copied next to the bundle's
``run.py`` as is.

What is reproduced (Pillow ``src/libImaging/Resample.c``; checked against Pillow 13.0.0's source):

* ``precompute_coeffs``: for output pixel ``i``, centre ``c = (i + 0.5) * in/out``; support ``s = max(in/out, 1)``;
  taps ``j`` from ``int(c - s + 0.5)`` to ``int(c + s + 0.5)`` (clamped to the image), weight
  ``tri((j - c + 0.5) / max(in/out, 1))``, normalised by their sequential sum, all in float64 as in C;
* ``normalize_coeffs_8bpc``: weights to integers ``round_half_away(w * 2**22)``;
* the 8-bit passes: ``acc = 2**21 + sum(pixel * weight)`` in int32, result ``clip(acc >> 22, 0, 255)``; the first
  pass's uint8 output feeds the second; a pass whose size does not change is skipped, an unchanged size is a copy;
* ``ImagingResampleInner``'s pass order, which changed in Pillow 13.0 (:func:`pillow_horizontal_first`): Pillow <= 12
  always resampled horizontally first, over the band of rows the vertical pass reads; Pillow 13 goes vertical first
  when the height shrinks by more than twice as many pixels as the width. Both are available (``horizontal_first``);
* the 32-bit float passes (Pillow mode ``"F"``): the same float64 weights, float64 accumulation in tap order, float32
  storage between and after the passes (:func:`pil_resize_float`).

The accumulation is vectorised as one loop over filter taps (at most ``2 * ceil(scale) + 1``, 17 for 1920 -> 240),
each step a gather and a multiply-add over the whole image: integer arithmetic identical to Pillow's, so the uint8
result is identical, and no BLAS is needed on the board.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["bilinear_coeffs", "pil_resize", "pil_resize_float", "pillow_horizontal_first"]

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


def pillow_horizontal_first(in_size: tuple[int, int], out_size: tuple[int, int]) -> bool:
    """Pass order of Pillow >= 13.0 (``ImagingResampleInner``): vertical first only when the height shrinks by more
    than twice as many pixels as the width does. Pillow <= 12.x always ran the horizontal pass first.

    The order matters because the intermediate image is rounded to uint8: the two orders differ by 1 on some pixels.
    Both sizes are ``(width, height)``. For the authors' 1920x1200 -> 240x384 both rules say horizontal first.
    """
    (in_w, in_h), (out_w, out_h) = in_size, out_size
    shrink_h = in_h - out_h
    return not (shrink_h > 0 and shrink_h > (in_w - out_w) * 2)


def _pass_8bpc(src: np.ndarray, index: np.ndarray, w: np.ndarray, axis: int) -> np.ndarray:
    """One 8-bit pass along ``axis`` (0 rows, 1 columns): ``clip((2**21 + sum_t pixel * k_t) >> 22)``, in int32.

    int32 cannot overflow: the weights are non-negative and sum to about ``2**22``, so the sum stays under
    ``255 * 2**22 * (1 + 2**-17) + 2**21 < 2**31``. Looping over taps (not output pixels) keeps every step a whole-
    image numpy operation.
    """
    k = _fixed_point(w)
    k = k.reshape(k.shape[:1] + (1,) * (src.ndim - 1 - axis) + k.shape[1:])
    shape = list(src.shape)
    shape[axis] = index.shape[0]
    acc = np.full(shape, _HALF, dtype=np.int32)
    tmp = np.empty(shape, dtype=np.int32)
    for t in range(index.shape[1]):
        np.multiply(np.take(src, index[:, t], axis=axis), k[..., t], out=tmp)
        acc += tmp
    return np.clip(acc >> PRECISION_BITS, 0, 255).astype(np.uint8)


def _pass_float(src: np.ndarray, index: np.ndarray, w: np.ndarray, axis: int) -> np.ndarray:
    """One float pass (Pillow's 32bpc path): float64 weights and sums in tap order, float32 result."""
    w = w.reshape(w.shape[:1] + (1,) * (src.ndim - 1 - axis) + w.shape[1:])
    shape = list(src.shape)
    shape[axis] = index.shape[0]
    acc = np.zeros(shape, dtype=np.float64)
    for t in range(index.shape[1]):
        acc += np.take(src, index[:, t], axis=axis) * w[..., t]
    return acc.astype(np.float32)


_Pass = Callable[[np.ndarray, np.ndarray, np.ndarray, int], np.ndarray]


def _resample(image: np.ndarray, size: tuple[int, int], one_pass: _Pass, horizontal_first: bool | None) -> np.ndarray:
    """Pillow's two-pass driver: passes whose size is unchanged are skipped, an unchanged image is copied."""
    out_w, out_h = _check_size(image, size)
    in_h, in_w = image.shape[:2]
    if (out_w, out_h) == (in_w, in_h):
        return image.copy()
    if horizontal_first is None:
        horizontal_first = pillow_horizontal_first((in_w, in_h), (out_w, out_h))
    out = image
    if horizontal_first:
        if out_h != in_h:
            v_index, v_w = bilinear_coeffs(in_h, out_h)
            # only the band of rows the vertical pass reads is resampled horizontally, as Pillow does (rows are
            # independent, so this saves work without changing a pixel)
            first, last = int(v_index[0, 0]), int(v_index.max()) + 1
            out = out[first:last]
        if out_w != in_w:
            out = one_pass(out, *bilinear_coeffs(in_w, out_w), 1)
        if out_h != in_h:
            out = one_pass(out, v_index - first, v_w, 0)
    else:
        if out_h != in_h:
            out = one_pass(out, *bilinear_coeffs(in_h, out_h), 0)
        if out_w != in_w:
            out = one_pass(out, *bilinear_coeffs(in_w, out_w), 1)
    return out


def pil_resize(image: np.ndarray, size: tuple[int, int], horizontal_first: bool | None = None) -> np.ndarray:
    """Bit-exact ``np.asarray(Image.fromarray(image).resize(size, Image.BILINEAR))`` for uint8 'L' or 'RGB' images.

    ``image``: uint8 ``(H, W)`` (Pillow mode 'L') or ``(H, W, C)`` (3 = 'RGB'; any C is resampled per channel, which
    is what Pillow does for every 8-bit multi-band mode except the premultiplied-alpha ones, LA and RGBA). ``size`` is
    ``(width, height)``, Pillow's order, not torchvision's: ``Resize((384, 240))`` is ``pil_resize(img, (240, 384))``.
    ``horizontal_first``: ``None`` follows Pillow >= 13.0 (:func:`pillow_horizontal_first`), ``True`` reproduces
    Pillow <= 12.x. Returns a new C-contiguous uint8 array of shape ``(height, width[, C])``.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise TypeError(f"pil_resize takes uint8 images (Pillow 'L'/'RGB'), got {image.dtype}; see pil_resize_float")
    return np.ascontiguousarray(_resample(image, size, _pass_8bpc, horizontal_first))


def pil_resize_float(image: np.ndarray, size: tuple[int, int], horizontal_first: bool | None = None) -> np.ndarray:
    """Pillow's BILINEAR resize of a float32 image (mode 'F'), per channel: float32 ``(height, width[, C])``.

    Same weights as :func:`pil_resize` but no fixed point and no 8-bit rounding between the passes (float64 sums,
    float32 storage, as Pillow's 32bpc path), so it matches ``Image.fromarray(image, "F").resize(...)`` exactly for
    finite inputs. Useful where the input is already float (renders, heat maps) or to get the antialiased resize of
    a uint8 image without its two roundings; it is not what the authors' pipeline computes for their 8-bit images,
    which is :func:`pil_resize`.
    """
    image = np.asarray(image, dtype=np.float32)
    return np.ascontiguousarray(_resample(image, size, _pass_float, horizontal_first))
