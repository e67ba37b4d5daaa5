"""The int8 scheme a QAT stage trains for: one typed object shared by the quantizer, the PTQ twin and the recipe.

Three schemes matter for this toolkit's targets (docs/qat.md):

- ``per_channel`` weights, uint8 asymmetric activations: what onnxruntime's PTQ ships today (ARM cores);
- ``per_tensor`` weights, every layer int8 (stem and both heads included): integer accelerators in the fabric;
- ``per_tensor`` + ``pow2``: every weight and activation scale a power of two, int8 symmetric activations
  (AMD's DPU: shifts instead of multipliers, one signed 8-bit format everywhere).
"""

from __future__ import annotations

import fnmatch
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, model_validator

from murso_edge.compress.pow2 import Pow2Rounding  # the PTQ rewrite's rules (numpy/onnx: no torchao to import)
from murso_edge.precision import Precision

WEIGHT_BITS = frozenset({2, 3, 4, 8})
INPUT_BITS = frozenset({4, 8})


class QatScheme(BaseModel):
    """Where and how the deployed graph is quantized. ``keep_float``: conv/linear module paths (globs) left float."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    weights: Literal["per_channel", "per_tensor"] = "per_channel"
    activations: Literal["uint8", "int8"] = "uint8"  # uint8: asymmetric; int8: symmetric (zero point 0)
    pow2: bool = False  # every scale 2^k (weights, activations; biases follow as s_in * s_w)
    pow2_rounding: Pow2Rounding = "up"
    keep_float: list[str] = []
    float_head_outputs: bool = True  # the Gemms' outputs (the pose itself) stay float, as in the PTQ artifact
    # activations: every activation scale learned in log2 from its calibrated value (qat/learned.py, TQT); all:
    # the weight scales too (per tensor or per channel, from the weights' own scale); off: the observers' ranges
    learn_scales: Literal["off", "activations", "all"] = "off"
    # below 8 bits (issue 26): module-path globs -> weight bits in {2, 3, 4, 8} (symmetric, narrow range
    # [-(2^(b-1)-1), 2^(b-1)-1] in the int8 container) and -> bits of the layer's *input* activation in {4, 8}
    # (the dtype's range cut to 2^b codes). The first matching pattern wins; unmatched layers stay 8 bits.
    weight_bits: dict[str, int] = {}
    input_bits: dict[str, int] = {}

    @model_validator(mode="after")
    def _check(self) -> QatScheme:
        if self.pow2 and self.weights != "per_tensor":
            raise ValueError("pow2 scales need per_tensor weights (one shift per layer)")
        if self.pow2_rounding != "up" and not self.pow2:
            raise ValueError("pow2_rounding is set but pow2 is not: set pow2: true")
        tables = (("weight_bits", self.weight_bits, WEIGHT_BITS), ("input_bits", self.input_bits, INPUT_BITS))
        for what, table, allowed in tables:
            for pattern, bits in table.items():
                if isinstance(bits, bool) or bits not in allowed:
                    raise ValueError(f"{what}.{pattern}: {bits!r} bits is not one of {sorted(allowed)}")
        return self

    def bits_of(self, path: str) -> tuple[int, int]:
        """(weight bits, input activation bits) of the layer at module ``path``."""
        w = next((b for p, b in self.weight_bits.items() if fnmatch.fnmatchcase(path, p)), 8)
        a = next((b for p, b in self.input_bits.items() if fnmatch.fnmatchcase(path, p)), 8)
        return w, a

    def weight_range(self, path: str) -> tuple[int, int]:
        """The codes a layer's weights may take: symmetric and narrow (zero point 0, -q_max..q_max), so b bits
        give 2^b - 1 levels: ternary at 2 bits, [-127, 127] at 8 as before."""
        q = 2 ** (self.bits_of(path)[0] - 1) - 1
        return -q, q

    def input_range(self, path: str) -> tuple[int, int]:
        """The codes a layer's input activation may take: the dtype's range at 8 bits (where QuantizeLinear
        saturates), 2^b codes at b < 8 (uint: 0..2^b-1; int: -2^(b-1)..2^(b-1)-1), which the artifact enforces
        with a Clip between QuantizeLinear and DequantizeLinear (QCDQ)."""
        bits = self.bits_of(path)[1]
        if bits == 8:
            return self.act_range
        return (0, 2**bits - 1) if self.activations == "uint8" else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)

    @property
    def act_dtype(self) -> torch.dtype:
        return torch.uint8 if self.activations == "uint8" else torch.int8

    @property
    def act_range(self) -> tuple[int, int]:
        """The codes an activation can take: the dtype's whole range, because that is where ONNX QuantizeLinear
        (and so the artifact in onnxruntime) saturates. A fake quantizer that clamped int8 at -127 would train a
        network that differs from the artifact wherever a value clips low (weights stay in [-127, 127])."""
        return (0, 255) if self.activations == "uint8" else (-128, 127)

    @property
    def every_layer(self) -> bool:
        """True when no Conv/Gemm may run in float (the accelerator schemes)."""
        return not self.keep_float

    @property
    def narrowed(self) -> bool:
        """Some layer goes below 8 bits: the artifact must be QCDQ (Clips), or ONNX would run it at 8."""
        return any(b != 8 for b in self.weight_bits.values()) or any(b != 8 for b in self.input_bits.values())

    def precision(self) -> Precision:
        """What the artifact computes: int8 with the ``keep_float`` layers in float and the narrowed patterns at
        their bits (the weight patterns in ``layers``, the input-activation ones in ``input_layers``)."""
        narrow = tuple((p, b) for p, b in self.weight_bits.items() if b != 8)
        floats = tuple((p, None) for p in dict.fromkeys(self.keep_float))
        inputs = tuple((p, b) for p, b in self.input_bits.items() if b != 8)
        return Precision(8, 8, self.pow2, narrow + floats, inputs)

    def describe(self) -> dict[str, object]:
        """The candidate's ``scheme`` entry in the report."""
        return {
            "weights": f"int8 symmetric {self.weights.replace('_', '-')}",
            "activations": f"{self.activations} {'symmetric' if self.activations == 'int8' else 'asymmetric'}",
            "pow2_scales": self.pow2,
            "pow2_rounding": self.pow2_rounding if self.pow2 else None,
            "keep_float": list(self.keep_float),
            "float_head_outputs": self.float_head_outputs,
            "learn_scales": self.learn_scales,
            **({"weight_bits": dict(self.weight_bits)} if self.weight_bits else {}),
            **({"input_bits": dict(self.input_bits)} if self.input_bits else {}),
        }
