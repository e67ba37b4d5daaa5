"""Sliding-window line buffers of a FINN dataflow design: the activation memory a KxK (or strided) convolution needs.

FINN lowers every convolution that is not pointwise-stride-1 to ``Im2Col`` + ``MatMul`` (qonnx
``LowerConvsToMatMul``: ``need_im2col`` unless k = 1, stride 1, no padding), then each ``Im2Col`` to an
``FMPadding`` (pad first: the window generator sees the *padded* input) and a ``ConvolutionInputGenerator`` (FINN
``InferConvInpGen``). Its RTL implementation (finn ``convolutioninputgenerator_rtl.py``, ``get_buffer_depth``, the
"default" style: an addressable cyclic buffer) holds, in words of ``SIMD * a`` bits::

    depth = ((K_h - 1) * W + (K_w - 1) + 1) * C / SIMD
            + max(0, (s_w - 1) - K_h * K_w) * C / SIMD
            + max(0, (s_h - 1) * W - K_h * K_w) * C / SIMD

with ``W`` the padded input width, ``C`` the input channels, ``a`` the input activation bits (dilation 1): K_h - 1
full rows plus K_w pixels, and for a stride > 1 the extra pre-load FINN adds. A depthwise convolution buffers the
same (its channels are interleaved in the stream). Here SIMD = 1 (fully folded, as the weights' count), so the
buffer is ``depth`` words ``a`` bits wide, mapped onto RAMB18s by the same aspect-ratio rule as the weights
(:func:`bram18`: one shape for the whole memory). FINN's own estimate for this generator
(``ConvolutionInputGenerator_rtl.bram_estimation``) differs: it picks the RAMB18 width from the depth (<= 512 -> 36,
.. > 8192 -> 1), stacks 16384-deep columns and lets the last, shallower part use a wider shape
(:func:`bram18_finn_swg`); it is recorded beside ours, since neither is Vivado's mapping.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

BRAM18_SHAPES = ((1, 16384), (2, 8192), (4, 4096), (9, 2048), (18, 1024), (36, 512))  # (width bits, depth)


def bram18(words: int, bits: int, pe: int = 1, simd: int = 1) -> int:
    """18 Kb block RAMs for a memory of ``words`` entries of ``bits`` (a layer's weights, a line buffer): a
    memory ``pe * simd * bits`` wide and ``words / (pe * simd)`` deep, in the cheapest RAMB18 aspect ratio (UG573:
    1x16384 .. 36x512; wider memories cascade blocks side by side, deeper ones stack)."""
    width, depth = pe * simd * bits, math.ceil(words / (pe * simd))
    if width <= 0 or depth <= 0:
        return 0
    return min(math.ceil(width / w) * math.ceil(depth / d) for w, d in BRAM18_SHAPES)


def _finn_width(depth: int) -> int:
    for limit, width in ((512, 36), (1024, 18), (2048, 9), (4096, 4), (8192, 2)):
        if depth <= limit:
            return width
    return 1


def bram18_finn_swg(depth: int, width: int) -> int:
    """RAMB18s of a ``depth`` x ``width``-bit sliding-window buffer as FINN's RTL generator estimates them (module
    docstring): full 16384-deep columns of 1-bit blocks, the remainder at the width its own depth allows. (FINN's
    formula also subtracts a column at exact multiples of 16384 deep, a quirk not followed here.)"""
    if depth <= 0 or width <= 0:
        return 0
    full, rest = divmod(depth, 16384)
    if full == 0:
        return math.ceil(width / _finn_width(depth))
    return full * width + (math.ceil(width / _finn_width(rest)) if rest else 0)


def needs_window(kernel: tuple[int, int], strides: tuple[int, int], pads: tuple[int, ...]) -> bool:
    """Whether FINN gives this convolution a sliding-window generator (qonnx ``LowerConvsToMatMul``'s rule)."""
    return any(p != 0 for p in pads) or tuple(kernel) != (1, 1) or tuple(strides) != (1, 1)


def window_depth(kernel: tuple[int, int], strides: tuple[int, int], width: int, channels: int, simd: int = 1) -> int:
    """Words in FINN's RTL sliding-window buffer (module docstring): ``width`` is the padded input width."""
    k_h, k_w = kernel
    s_h, s_w = strides
    cf = channels // simd
    base = ((k_h - 1) * width + (k_w - 1) + 1) * cf
    return base + max(0, (s_w - 1) - k_h * k_w) * cf + max(0, (s_h - 1) * width - k_h * k_w) * cf


@dataclass(frozen=True)
class LineBuffer:
    node: str
    kernel: tuple[int, int]
    strides: tuple[int, int]
    in_shape: tuple[int, int, int]  # (C, H, W) before padding
    padded_width: int
    bits: int  # input activation bits
    depth: int  # words of `bits` (SIMD = 1)
    line_buffer_bits: int
    bram18: int
    bram18_finn: int  # FINN's own estimate for the RTL sliding-window generator (bram18_finn_swg)

    def record(self) -> dict:
        d = asdict(self)
        return d | {k: list(v) for k, v in d.items() if isinstance(v, tuple)}


def line_buffer(node: str, kernel, strides, pads, in_shape: tuple[int, int, int], bits: int) -> LineBuffer | None:
    """The line buffer of one convolution (``pads`` ONNX-ordered: top, left, bottom, right), None when FINN needs no
    window generator for it (pointwise, stride 1, unpadded)."""
    kernel, strides, pads = tuple(kernel), tuple(strides), tuple(pads)
    if not needs_window(kernel, strides, pads):
        return None
    c, _, w = in_shape
    w_pad = w + pads[1] + pads[3]
    depth = window_depth(kernel, strides, w_pad, c)
    return LineBuffer(node, kernel, strides, tuple(in_shape), w_pad, bits, depth, depth * bits, bram18(depth, bits),
                      bram18_finn_swg(depth, bits))  # fmt: skip
