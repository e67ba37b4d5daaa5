"""Quantization-aware training with torchao's PT2E flow, for the int8 schemes Zynq targets run (docs/qat.md).

The stage (``kind: qat`` in a recipe) lives in :mod:`murso_edge.qat.stage`; the pieces are usable on their own:
:class:`MursoQuantizer` (where fake quantization goes), :func:`prepare_qat_model` / :func:`calibrate` /
:func:`convert` (the verbs), :func:`export_qdq` (the ONNX artifact), :func:`round_qdq_scales_pow2` (power-of-two
scales for a PTQ model) and :func:`describe_qdq` (what a QDQ file really contains).

Nothing is imported here: importing torchao takes seconds and prints warnings about CUDA kernels, and parsing a
recipe (which names the ``qat`` stage's settings) must not pay for it. Import the modules you use.
"""
