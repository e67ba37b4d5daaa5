"""Relative ESA degradation of ONNX artifacts against their float input model on a slice of an image folder, with
the paired SE: a second, independent look at a shifted set where a report's figure sits near 2 SE.

    murso-edge synth --out /tmp/robust-data/shift-textures-1500 --n 1500 --seed 104 --size 192x120 --ext png \
        --split test --scene shift-textures
    python benchmarks/paired_shift.py models/broad-8bins.pt /tmp/robust-data/shift-textures-1500 300 1500 \
        out/robustness/qat-int8-per-tensor-broad-8bins/model_ptq-per-tensor.onnx ...

Images ``start`` to ``end - 1`` of the folder (a report's set of n images is 0 to n - 1, so ``start = n`` gives
images no earlier figure saw). The float model runs in torch, each artifact in onnxruntime (as in a report); one
JSON line per artifact.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from murso_edge.data.speed import SpeedDataset, Subset
from murso_edge.evaluate import torch_predictor
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.pipeline.report import paired_se_rel
from murso_edge.pipeline.shift_eval import score_many
from murso_edge.runtime.ort import OrtPosePredictor


def main() -> None:
    model_path, folder, start, end = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    artifacts = [Path(a) for a in sys.argv[5:]]
    model, meta = load_checkpoint(model_path)
    model.eval()
    data = Subset(SpeedDataset(folder, "test"), np.arange(start, end))
    predictors = {"float": torch_predictor(model), **{str(a): OrtPosePredictor(a, threads=1) for a in artifacts}}
    res = score_many(predictors, data, meta.preprocessing, 32)
    base = res.pop("float")
    for a, r in res.items():
        print(
            json.dumps(
                {
                    "artifact": a,
                    "float": model_path,
                    "images": f"{folder} [{start}, {end})",
                    "n_images": r["n_images"],
                    "esa_float": base["esa"],
                    "esa": r["esa"],
                    "esa_rel": (r["esa"] - base["esa"]) / base["esa"],
                    "esa_rel_se": paired_se_rel(r["per_image"]["score"], base["per_image"]["score"]),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
