"""Quantization-aware training with torchao's PT2E flow, for the int8 schemes Zynq targets run (docs/qat.md).

The stage (``kind: qat`` in a recipe) lives in :mod:`murso_edge.qat.stage`; the pieces are usable on their own:
:class:`MursoQuantizer` (where fake quantization goes), :func:`prepare_qat_model` / :func:`calibrate` /
:func:`convert` (the verbs), :func:`export_qdq` (the ONNX artifact), :func:`round_qdq_scales_pow2` (power-of-two
scales for a PTQ model) and :func:`describe_qdq` (what a QDQ file really contains).
"""

from murso_edge.qat.check import describe_qdq
from murso_edge.qat.export import export_qdq
from murso_edge.qat.pow2 import round_qdq_scales_pow2
from murso_edge.qat.prepare import FakeQuantPose, FreezeObservers, calibrate, convert, prepare_qat_model
from murso_edge.qat.quantizer import MursoQuantizer
from murso_edge.qat.scheme import QatScheme

__all__ = [
    "FakeQuantPose",
    "FreezeObservers",
    "MursoQuantizer",
    "QatScheme",
    "calibrate",
    "convert",
    "describe_qdq",
    "export_qdq",
    "prepare_qat_model",
    "round_qdq_scales_pow2",
]
