"""Run a pose model (torch module or any batch predictor) over a PoseDataset and score it with the ESA metric.

The float model, the int8 ONNX artifact and the board runtime are all scored by :func:`evaluate_predictor` on the
same images with the same decoding: only the ``predict`` callable changes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from murso_edge.data.base import PoseDataset
from murso_edge.data.preprocess import to_input
from murso_edge.errors import UserError
from murso_edge.metrics.esa import distance_breakdown, esa_score
from murso_edge.model.checkpoint import Preprocessing
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.progress import Progress

BatchPredictor = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # x (B,3,H,W) -> q (B,4), t (B,3)


def torch_predictor(model: MobileURSONet, device: str = "cpu") -> BatchPredictor:
    model = model.to(device).eval()

    def predict(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, t = model.predict(torch.from_numpy(x).to(device))
        return q.cpu().numpy(), t.cpu().numpy()

    return predict


def predict_dataset(
    predict: BatchPredictor, data: PoseDataset, pre: Preprocessing, batch_size: int = 32, progress: str | None = None
) -> dict[str, np.ndarray]:
    """Predictions and labels for every sample: ``q_pred``, ``t_pred``, ``q_true``, ``t_true``, ``names``.

    ``progress`` names the progress bar / lines (murso_edge.progress), which show the ESA of the images so far."""
    if batch_size < 1:
        raise UserError(f"batch size must be >= 1, got {batch_size}")
    out: dict[str, list] = {"q_pred": [], "t_pred": [], "q_true": [], "t_true": [], "names": []}
    idx = list(range(len(data)))
    bar = Progress(progress or "evaluate", len(idx), disable=not progress)

    def esa_so_far() -> dict[str, float]:
        try:
            parts = [np.concatenate(out[k]) for k in ("q_true", "t_true", "q_pred", "t_pred")]
            return {"esa": esa_score(*parts)["esa"]} if parts[0].size and not np.isnan(parts[0]).any() else {}
        except ValueError:  # a non-finite pose: the final scoring reports it, the progress line just omits ESA
            return {}

    for start in range(0, len(idx), batch_size):
        samples = [data[i] for i in idx[start : start + batch_size]]
        x = np.stack([to_input(s.image, pre) for s in samples])
        q, t = predict(x)
        out["q_pred"].append(np.asarray(q, np.float64))
        out["t_pred"].append(np.asarray(t, np.float64))
        out["q_true"].append(np.stack([s.q if s.q is not None else np.full(4, np.nan) for s in samples]))
        out["t_true"].append(np.stack([s.t if s.t is not None else np.full(3, np.nan) for s in samples]))
        out["names"] += [s.name for s in samples]
        bar.update(len(samples), esa_so_far)
    bar.close()
    return {k: (np.concatenate(v) if k != "names" else np.array(v)) for k, v in out.items()}


def score_predictions(preds: dict[str, np.ndarray], speedplus_floors: bool = False) -> dict[str, Any]:
    """ESA means (JSON keys ``esa``, ``e_q_deg``, ``e_t_rel``, ``e_t_m``, ``n_images``) and a distance breakdown."""
    if np.isnan(preds["q_true"]).any():
        raise ValueError("cannot score a split without labels")
    res = esa_score(preds["q_true"], preds["t_true"], preds["q_pred"], preds["t_pred"], speedplus_floors)
    res["by_distance"] = distance_breakdown(preds["t_true"], res)
    return res


def evaluate_predictor(
    predict: BatchPredictor, data: PoseDataset, pre: Preprocessing, batch_size: int = 32, progress: str | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    preds = predict_dataset(predict, data, pre, batch_size, progress)
    return score_predictions(preds), preds
