"""Quantization-aware training with torchao's PT2E flow, for the int8 schemes Zynq targets run (docs/qat.md).

The stage (``kind: qat`` in a recipe) lives in :mod:`murso_edge.qat.stage`; the pieces are usable on their own:
:class:`MursoQuantizer` (where fake quantization goes), :func:`prepare_qat_model` / :func:`calibrate` /
:func:`convert` (the verbs), :func:`export_qdq` (the ONNX artifact) and :func:`describe_qdq` (what a QDQ file
really contains). Power-of-two scales for a PTQ model (the QAT scheme's twin) are PTQ code:
:mod:`murso_edge.compress.pow2`, whose rounding rules the observers here share.

Nothing is imported here: importing torchao takes seconds and prints warnings about CUDA kernels, and parsing a
recipe (which names the ``qat`` stage's settings) must not pay for it. Import the modules you use.
"""

import logging


class _DropKernelNoise(logging.Filter):
    """torchao logs a WARNING for every optional CUDA kernel library it cannot load (mxfp8, cutlass, triton) and torch's
    pytree one for an Enum torchao registers: on a CPU host neither says anything to the user, and both landed
    in the middle of the stage's progress output. Every other message from these loggers passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        kernel = (msg.startswith("Failed to load") and ".so" in msg) or "Detected no triton" in msg
        return not kernel and "is an Enum subclass" not in msg


for _name in ("torchao", "torchao.kernel.intmm", "torch.utils._pytree"):
    logging.getLogger(_name).addFilter(_DropKernelNoise())
