"""The onnxruntime backend: the candidate's ONNX with pose decoding appended, and the torch-free ``run.py``.

Files: ``model.qdq.onnx`` (``model.float.onnx`` for an fp32 candidate; the graph maps an image to ``position`` and
``quaternion``; standard ONNX operators, the input for TVM or another runtime), ``model.onnx`` (the same graph as
onnxruntime fuses it, saved offline without x86-only rewrites: what ``run.py`` runs, with graph optimisations off,
so that x86 and ARM execute the same kernels; see ``export/ort_optimize.py``) and ``run.py`` (the board runtime,
:mod:`murso_edge.board.runtime`).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from onnxruntime import __version__ as ort_version

from murso_edge.board import runtime as board
from murso_edge.export.backends import BackendFiles, ExportJob
from murso_edge.export.decode_graph import append_decoding
from murso_edge.export.onnx_graph import save_onnx_atomic, set_meta
from murso_edge.export.ort_optimize import HOST_ONLY_OPTIMIZERS, optimize_offline


def build(job: ExportJob, stage: Path) -> BackendFiles:
    meta, pre = job.meta, job.meta.preprocessing
    decoded = append_decoding(job.proto, meta.model.orientation_bins(), meta.model.position_encoding)
    set_meta(decoded, meta)
    portable = "model.qdq.onnx" if job.numerics.quantized else "model.float.onnx"
    save_onnx_atomic(decoded, stage / portable)
    optimize_offline(stage / portable, stage / "model.onnx")
    shutil.copyfile(board.__file__, stage / "run.py")
    return BackendFiles(
        manifest={
            "model": "model.onnx",
            "graph": {
                "pre_optimized": True,
                "optimized_by": f"onnxruntime {ort_version} (ORT_ENABLE_ALL without {', '.join(HOST_ONLY_OPTIMIZERS)})",
                "load_with": "graph optimizations disabled (ORT_DISABLE_ALL)",
                "portable_model": portable,
            },
            "runtime": "run.py",
            "inputs": {"image": ["batch", 3, pre.input_height, pre.input_width]},
            "outputs": {"position": ["batch", 3], "quaternion": ["batch", 4]},
        },
        decoding_in_graph=True,
        requirements=["numpy", "onnxruntime", "opencv-python-headless"],
    )
