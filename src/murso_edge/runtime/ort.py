"""onnxruntime predictor for murso-edge ONNX artifacts (float or QDQ int8), with the float model's decoding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from murso_edge.errors import UserError
from murso_edge.export.onnx_graph import get_meta
from murso_edge.export.ort_optimize import portable_session, session_options
from murso_edge.model.ursonet import decode_orientation, decode_position

ort.set_default_logger_severity(3)


def make_session(path: Path | str, threads: int | None = None) -> ort.InferenceSession:
    """The host's fastest session (all of onnxruntime's rewrites): used for latency figures."""
    return ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])


class OrtPosePredictor:
    """Callable ``x (B,3,H,W) float32 -> (q (B,4), t (B,3))`` over an ONNX artifact written by murso-edge."""

    def __init__(self, path: Path | str, threads: int | None = None) -> None:
        path = Path(path)
        if not path.is_file():
            raise UserError(f"{path}: model file not found")
        try:
            proto = onnx.load(str(path), load_external_data=False)
        except Exception as exc:  # noqa: BLE001 - a user's file that onnx cannot parse
            raise UserError(f"{path}: not a readable ONNX model ({type(exc).__name__})") from None
        meta = get_meta(proto)
        if meta is None:
            raise UserError(f"{path}: ONNX model has no murso_edge metadata (not written by murso-edge)")
        self.meta, self.path = meta, path
        # Accuracy is measured on the kernels the board runs (see export/ort_optimize.py), not x86-only ones.
        self.session = portable_session(path, threads)
        self.bins = meta.model.orientation_bins()  # a pruned head's kept bins

    def raw(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos, ori = self.session.run(["pos", "ori"], {"image": np.ascontiguousarray(x, dtype=np.float32)})
        return pos, ori

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos, ori = self.raw(x)
        q = decode_orientation(torch.from_numpy(ori), self.bins)
        t = decode_position(torch.from_numpy(pos), self.meta.model.position_encoding)
        return q.numpy(), t.numpy()
