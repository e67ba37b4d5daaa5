"""Score several models on one dataset in one pass: every image is rendered (or decoded) and pre-processed once,
then given to each model in turn.

Why one pass: a shift set is scored by the baseline and every candidate (three to eight models); rendering a
synthetic image costs more than running the int8 model on it, so scoring model by model would multiply the time
of the shifted sets by the number of models. The figures are the ones :func:`murso_edge.evaluate.evaluate_predictor`
gives for each model alone (same batches, same pre-processing, same scoring; a test holds them equal).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from murso_edge.data.base import PoseDataset
from murso_edge.data.preprocess import to_input
from murso_edge.evaluate import BatchPredictor, score_predictions
from murso_edge.model.checkpoint import Preprocessing
from murso_edge.progress import Progress


def predict_many(
    predictors: dict[str, BatchPredictor],
    data: PoseDataset,
    pre: Preprocessing,
    batch_size: int = 32,
    progress: str | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Predictions of each model (``q_pred``, ``t_pred``) and the labels (``q_true``, ``t_true``, ``names``), per
    model name, as :func:`murso_edge.evaluate.predict_dataset` returns them."""
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    preds: dict[str, dict[str, list]] = {k: {"q_pred": [], "t_pred": []} for k in predictors}
    labels: dict[str, list] = {"q_true": [], "t_true": [], "names": []}
    bar = Progress(progress or "evaluate", len(data), disable=not progress)
    for start in range(0, len(data), batch_size):
        samples = [data[i] for i in range(start, min(start + batch_size, len(data)))]
        x = np.stack([to_input(s.image, pre) for s in samples])
        for name, predict in predictors.items():
            q, t = predict(x)
            preds[name]["q_pred"].append(np.asarray(q, np.float64))
            preds[name]["t_pred"].append(np.asarray(t, np.float64))
        labels["q_true"].append(np.stack([s.q if s.q is not None else np.full(4, np.nan) for s in samples]))
        labels["t_true"].append(np.stack([s.t if s.t is not None else np.full(3, np.nan) for s in samples]))
        labels["names"] += [s.name for s in samples]
        bar.update(len(samples))
    bar.close()
    common = {k: (np.concatenate(v) if k != "names" else np.array(v)) for k, v in labels.items()}
    return {name: {**{k: np.concatenate(v) for k, v in p.items()}, **common} for name, p in preds.items()}


def score_many(
    predictors: dict[str, BatchPredictor],
    data: PoseDataset,
    pre: Preprocessing,
    batch_size: int = 32,
    progress: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Each model's :func:`murso_edge.evaluate.score_predictions` result on ``data`` (``per_image.score`` included,
    for paired standard errors)."""
    return {k: score_predictions(p) for k, p in predict_many(predictors, data, pre, batch_size, progress).items()}
