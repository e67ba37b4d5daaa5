"""What ``prune_channels`` costs before any fine-tuning: one model pruned several ways, each scored against the
float model on the same validation images (paired per image, SE), to choose which blocks and how much to prune.

    python benchmarks/prune_channels_sweep.py models/reference-8bins.pt 1000 "15,16,17:0.5" "12,13,14,15,16,17:0.5"

A spec is ``BLOCKS:KEEP[:IMPORTANCE[:COMPENSATE]]`` (importance activation | l2, compensate mean | regression |
none); the importance and the compensation read 256 calibration images (seed 2). One JSON row per spec on stdout.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch

from murso_edge.data.preprocess import to_input
from murso_edge.data.sources import open_dataset
from murso_edge.evaluate import predict_dataset, score_predictions, torch_predictor
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.model.ursonet import count_parameters
from murso_edge.prune.stage import PruneChannelsSettings, select_and_prune_channels


def _scores(model, data, pre) -> np.ndarray:
    return score_predictions(predict_dataset(torch_predictor(model), data, pre, 32))["per_image"]["score"]


def main() -> None:
    path, n, specs = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    torch.manual_seed(0)
    model, meta = load_checkpoint(path)
    val = open_dataset("synthetic", "val", meta, n)
    cal = open_dataset("synthetic", "calib", meta, 256)
    x = _calibration_batches(cal, meta.preprocessing)
    base = _scores(model, val, meta.preprocessing)
    for spec in specs:
        parts = spec.split(":")
        blocks = [int(b) for b in parts[0].split(",")]
        cfg = PruneChannelsSettings(
            blocks=blocks,
            keep=float(parts[1]),
            importance=parts[2] if len(parts) > 2 else "activation",
            compensate=parts[3] if len(parts) > 3 else "mean",
        )
        pruned, _ = select_and_prune_channels(cfg, model, x if cfg.uses_calibration() else None)
        s = _scores(pruned, val, meta.preprocessing)
        d = s - base
        se = float(d.std(ddof=1) / np.sqrt(len(d)) / base.mean())
        row = {
            "spec": spec, "n_images": len(d), "parameters": count_parameters(pruned),
            "esa_float": float(base.mean()), "esa_pruned": float(s.mean()),
            "esa_rel": float(d.mean() / base.mean()), "esa_rel_se": se,
        }  # fmt: skip
        print(json.dumps(row), flush=True)


def _calibration_batches(data, pre, batch_size: int = 32) -> list[torch.Tensor]:
    """Pre-processed calibration images as the stages see them (``StageContext.calibration_arrays``)."""
    return [
        torch.from_numpy(np.stack([to_input(data[i].image, pre) for i in range(s, min(s + batch_size, len(data)))]))
        for s in range(0, len(data), batch_size)
    ]


if __name__ == "__main__":
    main()
