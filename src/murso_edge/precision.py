"""The numerics of a candidate artifact, as a value: what the stage that wrote it declares, what the report records,
what ``gate``, ``export`` and the target profiles' latency estimate read.

A small frozen dataclass instead of free text, so that a reader asks ``precision.integer_compute`` rather than
comparing strings, and a new format (4-bit weights, weight-only int8, per-layer bits) is one more value, not an edit
of every reader. The report keeps writing the short ``label`` under ``precision`` (``"fp32"``, ``"int8"``: the values
users' scripts read) and the whole description under ``numerics`` (:meth:`Precision.record`).

Leaf module (standard library only): ``budget`` and ``export`` read it without importing torch or the pipeline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

BITS = range(2, 17)  # integer widths a quantized tensor may have


@dataclass(frozen=True)
class Precision:
    """``weights`` / ``activations``: bits of the quantized tensors, None for float32; ``pow2_scales``: every
    quantization scale is a power of two (fixed point); ``layers``: (module path or glob pattern, weight bits or None
    for float) for the layers that differ from ``weights`` (``keep_float`` layers, mixed bits), sorted."""

    weights: int | None = None
    activations: int | None = None
    pow2_scales: bool = False
    layers: tuple[tuple[str, int | None], ...] = ()
    input_layers: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        for what, bits in (("weights", self.weights), ("activations", self.activations)):
            if bits is not None and (isinstance(bits, bool) or not isinstance(bits, int) or bits not in BITS):
                raise ValueError(f"{what}: {bits!r} bits is not an integer width in {BITS.start}..{BITS.stop - 1}")
        if self.pow2_scales and not self.quantized:
            raise ValueError("pow2_scales: a float model has no quantization scales")
        layers = []
        for item in self.layers:
            if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)):
                raise ValueError(f"layers: {item!r} is not a (layer pattern, bits) pair")
            pattern, bits = item
            if bits is not None and (isinstance(bits, bool) or not isinstance(bits, int) or bits not in BITS):
                raise ValueError(f"layers: {pattern!r}: {bits!r} bits is not an integer width or null (float)")
            layers.append((pattern, bits))
        if len({p for p, _ in layers}) != len(layers):
            raise ValueError("layers: a layer pattern is listed twice")
        object.__setattr__(self, "layers", tuple(sorted(layers)))
        inputs = []
        for item in self.input_layers:
            ok = isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)
            if not ok or isinstance(item[1], bool) or not isinstance(item[1], int) or item[1] not in BITS:
                raise ValueError(f"input_layers: {item!r} is not a (layer, integer bits) pair")
            inputs.append((item[0], item[1]))
        if inputs and self.activations is None:
            raise ValueError("input_layers: a model with float activations has no input bits to vary")
        object.__setattr__(self, "input_layers", tuple(sorted(inputs)))

    @property
    def quantized(self) -> bool:
        """Whether any tensor is stored as integers (the artifact carries quantization parameters)."""
        return self.weights is not None or self.activations is not None

    @property
    def integer_compute(self) -> bool:
        """Whether the layers compute on integers: quantized weights *and* activations. Weight-only quantization
        stores integers but dequantizes them and computes in float."""
        return self.weights is not None and self.activations is not None

    @property
    def label(self) -> str:
        """The short name the report writes under ``precision``: ``fp32``, ``int8`` (every quantized tensor 8 bits;
        float layers allowed), ``w8a32`` (weights and activations differ), ``mixed`` (per-layer integer bits)."""
        if not self.quantized:
            return "fp32"
        if any(b is not None and b != self.weights for _, b in self.layers) or self.input_layers:
            return "mixed"
        if self.weights == self.activations:
            return f"int{self.weights}"
        return f"w{self.weights or 32}a{self.activations or 32}"

    @property
    def name(self) -> str:
        """The label with the scale format: ``int8-pow2`` for power-of-two (fixed-point) scales."""
        return self.label + ("-pow2" if self.pow2_scales else "")

    def record(self) -> dict[str, Any]:
        """The JSON form the report writes under a candidate's ``numerics``."""
        return {
            "name": self.name,
            "weights_bits": self.weights,
            "activations_bits": self.activations,
            "pow2_scales": self.pow2_scales,
            "layers": {p: b for p, b in self.layers},
            **({"input_layers": {p: b for p, b in self.input_layers}} if self.input_layers else {}),
        }

    @classmethod
    def from_record(cls, rec: Any) -> Precision:
        """Inverse of :meth:`record`; ValueError naming the field for anything else (reports are untrusted)."""
        if not isinstance(rec, dict):
            raise ValueError("expected a mapping")
        unknown = set(rec) - {"name", "weights_bits", "activations_bits", "pow2_scales", "layers", "input_layers"}
        if unknown:
            raise ValueError(f"unknown key {sorted(unknown)[0]!r}")
        layers, inputs = rec.get("layers", {}), rec.get("input_layers", {})
        pow2 = rec.get("pow2_scales", False)
        if not isinstance(layers, dict) or not isinstance(inputs, dict) or not isinstance(pow2, bool):
            raise ValueError("layers and input_layers must be mappings and pow2_scales a boolean")
        p = cls(rec.get("weights_bits"), rec.get("activations_bits"), pow2, tuple(layers.items()),
                tuple(inputs.items()))  # fmt: skip
        if "name" in rec and rec["name"] != p.name:
            raise ValueError(f"name {rec['name']!r} does not describe these numerics ({p.name!r})")
        return p

    @classmethod
    def parse(cls, text: str) -> Precision:
        """A precision from its name: ``fp32``, ``intN``, ``intN-pow2``, ``wNaM`` (reports written before
        ``numerics`` existed carry only ``fp32`` or ``int8``)."""
        base, pow2 = (text[: -len("-pow2")], True) if text.endswith("-pow2") else (text, False)
        if base == "fp32" and not pow2:
            return FP32
        try:
            if base.startswith("int"):
                bits = int(base[3:])
                return cls(bits, bits, pow2)
            if base.startswith("w") and "a" in base:
                w, a = (int(x) for x in base[1:].split("a", 1))
                return cls(None if w == 32 else w, None if a == 32 else a, pow2)
        except ValueError:
            pass
        raise ValueError(f"{text!r} is not a precision name (fp32, int8, int8-pow2, w8a32, ...)")

    @classmethod
    def of_candidate(cls, entry: dict[str, Any]) -> Precision:
        """The precision a report's candidate entry declares: its ``numerics`` when present (checked against its
        ``precision`` label), else the label alone (report v2 before ``numerics``)."""
        label = entry.get("precision")
        if not isinstance(label, str):
            raise ValueError("'precision' is not a string")
        if "numerics" not in entry:
            return cls.parse(label)
        p = cls.from_record(entry["numerics"])
        if p.label != label:
            raise ValueError(f"'precision' {label!r} disagrees with 'numerics' ({p.label!r})")
        return p


FP32 = Precision()
INT8 = Precision(8, 8)
INT8_POW2 = Precision(8, 8, pow2_scales=True)


def int8(pow2_scales: bool = False, float_layers: list[str] | tuple[str, ...] = ()) -> Precision:
    """An int8 (weights and activations) precision with ``float_layers`` (patterns) kept in float."""
    return Precision(8, 8, pow2_scales, tuple((p, None) for p in dict.fromkeys(float_layers)))
