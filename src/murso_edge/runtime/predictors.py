"""Batch predictors behind one signature, so that float and int8 are scored by the same code.

``open_predictor`` takes a murso-edge checkpoint (torch) or an ONNX model written by ``murso-edge quantize`` (run by
onnxruntime, with the same decoding as the float model).
"""

from __future__ import annotations

from pathlib import Path

from murso_edge.errors import UserError
from murso_edge.evaluate import BatchPredictor, torch_predictor
from murso_edge.model.checkpoint import CheckpointMeta, load_checkpoint


def open_predictor(path: Path, expect_bins: int | None | str = "any") -> tuple[BatchPredictor, CheckpointMeta]:
    path = Path(path)
    if path.suffix == ".onnx":
        from murso_edge.runtime.ort import OrtPosePredictor

        pred = OrtPosePredictor(path)
        if expect_bins != "any" and pred.meta.model.bins != expect_bins:
            raise UserError(f"{path}: model has bins={pred.meta.model.bins}, but bins={expect_bins} was asked for")
        return pred, pred.meta
    if not path.exists():
        raise UserError(f"{path}: model file not found")
    model, meta = load_checkpoint(path, expect_bins)
    return torch_predictor(model), meta
