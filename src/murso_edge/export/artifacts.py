"""One place for what the pipeline's artifacts are called and how their provenance is recorded.

compress, gate and export import these names instead of spelling ``model_int8.onnx`` themselves; the exporter's
node-naming rule (how an ONNX node maps back to the torch module that produced it) lives here too, for both
exporters: the TorchScript exporter encodes the module path in the node name, the dynamo exporter (used for PT2E
QAT graphs) records it in the node's ``metadata_props``.
"""

from __future__ import annotations

import ast
import hashlib
import platform
import re
import sys
from pathlib import Path
from typing import Any

import onnx

REPORT_JSON = "report.json"
REPORT_MD = "report.md"
FP32_CANDIDATE = "fp32"
NAME_SCOPES_KEY = "pkg.torch.onnx.name_scopes"  # where the dynamo exporter records module scopes
CANDIDATE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def artifact_filename(candidate: str) -> str:
    """``int8`` -> ``model_int8.onnx``: the file a candidate is written to in the output folder."""
    if not CANDIDATE_NAME.match(candidate):
        raise ValueError(f"candidate name {candidate!r}: use letters, digits, '_', '.', '-' (at most 64)")
    return f"model_{candidate}.onnx"


def sha256_file(path: Path | str, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def file_record(path: Path) -> dict[str, Any]:
    return {"bytes": path.stat().st_size, "sha256": sha256_file(path)}


def versions() -> dict[str, str]:
    """Tool and library versions, recorded in every report and bundle manifest."""
    import numpy as np
    import onnxruntime
    import torch

    from murso_edge import __version__

    return {
        "murso_edge": __version__,
        "torch": str(torch.__version__),
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }


def initializer_bytes(proto: onnx.ModelProto) -> int:
    """Bytes of every stored tensor (weights, biases, scales, zero points) at its stored precision."""
    return sum(onnx.numpy_helper.to_array(init).nbytes for init in proto.graph.initializer)


def _from_node_name(node_name: str) -> str:
    """TorchScript exporter: ``/features/features.1/conv/conv.0/conv.0.0/Conv`` -> ``features.1.conv.0.0``
    (each scope repeats its parent's local name for Sequential children)."""
    parts = [p for p in node_name.split("/") if p][:-1]
    if not parts:
        return node_name
    path, prev = parts[0], parts[0]
    for comp in parts[1:]:
        path += comp[len(prev) :] if comp.startswith(prev + ".") else "." + comp
        prev = comp
    return path


def scope_module_path(node: onnx.NodeProto) -> str | None:
    """Dynamo exporter: the innermost named module scope recorded on ``node``, None when it records none.

    The record is a Python list literal of scope names, outermost first, ending with the node's own name, e.g.
    ``"['', 'features.1', 'conv2d_1']"`` (read as a literal, not a pattern: a name may hold a quote)."""
    for prop in node.metadata_props:
        if prop.key == NAME_SCOPES_KEY:
            try:
                scopes = ast.literal_eval(prop.value)
            except (ValueError, SyntaxError, MemoryError, RecursionError):
                return None
            if not isinstance(scopes, list | tuple):
                return None
            named = [s for s in scopes[:-1] if isinstance(s, str) and s]
            return named[-1] if named else None
    return None


def module_path(node: onnx.NodeProto | str) -> str:
    """The torch module path that produced an ONNX node, for either exporter (see the module docstring)."""
    if isinstance(node, str):
        return _from_node_name(node)
    return scope_module_path(node) or _from_node_name(node.name)
