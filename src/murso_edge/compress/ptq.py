"""int8 post-training quantization of an ONNX graph with onnxruntime's static quantizer (QDQ format).

onnxruntime.quantization is the engine (calibrators, QDQ insertion, per-channel weights); this module maps the
recipe's settings onto it and resolves ``keep_float`` patterns against the module paths the exporter records
(``murso_edge.export.artifacts.module_path``: ``/features/features.0/features.0.0/Conv`` -> ``features.0.0``).
"""

from __future__ import annotations

import contextlib
import fnmatch
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import onnx
from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

from murso_edge.compress.ptq_settings import ActivationSettings, CalibrationSettings, WeightSettings
from murso_edge.compress.recipe_v1 import QuantizeSettings
from murso_edge.errors import UserError
from murso_edge.export.artifacts import module_path


class PtqLike(Protocol):
    """What the quantizer reads from a ptq stage's settings (recipe v1's ``quantize:`` section has it too)."""

    weights: WeightSettings
    activations: ActivationSettings
    calibration: CalibrationSettings
    float_head_outputs: bool
    keep_float: list[str]


METHODS = {
    "minmax": CalibrationMethod.MinMax,
    "percentile": CalibrationMethod.Percentile,
    "entropy": CalibrationMethod.Entropy,
}


def resolve_keep_float(proto: onnx.ModelProto, patterns: list[str]) -> list[str]:
    """ONNX node names whose module path (or node name) matches a pattern; a pattern matching nothing is an error."""
    names: list[str] = []
    for pat in patterns:
        hit = [
            n.name
            for n in proto.graph.node
            if n.op_type in ("Conv", "Gemm", "MatMul")
            and (fnmatch.fnmatchcase(module_path(n), pat) or fnmatch.fnmatchcase(n.name, pat))
        ]
        if not hit:
            raise UserError(f"quantize.keep_float: pattern {pat!r} matches no Conv/Gemm layer")
        names += [h for h in hit if h not in names]
    return names


@contextlib.contextmanager
def _quiet_root_logger() -> Iterator[None]:
    """onnxruntime's quantizer logs through the root logger at INFO/WARNING for every node; quiet it for the call
    only, and give the process its logging configuration back afterwards."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def quantize_int8(fp32_path: Path, out_path: Path, reader, settings: QuantizeSettings | PtqLike) -> list[str]:
    """Write the QDQ int8 model; returns the node names kept in float."""
    proto = onnx.load(str(fp32_path))
    keep = resolve_keep_float(proto, settings.keep_float)
    cal = settings.calibration
    extra = {
        "ActivationSymmetric": settings.activations.symmetric,
        "WeightSymmetric": True,
        "CalibMovingAverage": cal.moving_average,
        # The heads' outputs are the pose itself: quantizing them to 8 bits would put a step of
        # range/255 on log z and on every logit (1.4 % of distance for a typical range). The Gemms still run
        # on int8 weights and activations; only their outputs stay float.
        "OpTypesToExcludeOutputQuantization": ["Gemm"] if settings.float_head_outputs else [],
        # Not "CalibMaxIntermediateOutputs": in onnxruntime 1.32 MinMaxCalibrater.collect_data drops the
        # collected batches when that limit is reached instead of merging their ranges.
    }
    if cal.method in ("percentile", "entropy"):
        extra["CalibNumBins"] = cal.num_bins
    if cal.method == "percentile":
        extra["CalibPercentile"] = cal.percentile
    with _quiet_root_logger():
        quantize_static(
            str(fp32_path),
            str(out_path),
            reader,
            quant_format=QuantFormat.QDQ,
            per_channel=settings.weights.per_channel,
            activation_type=QuantType.QUInt8 if settings.activations.dtype == "uint8" else QuantType.QInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=keep,
            calibrate_method=METHODS[cal.method],
            extra_options=extra,
        )
    return keep
