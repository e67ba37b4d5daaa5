"""ESA of a model on scene presets, with the standard error of the mean ESA (per-image scores' std / sqrt(n)).

Each preset renders at the model's input size with its own seed (the test split's, seed 3, for presets without
one), exactly what ``murso-edge evaluate --scene NAME --n N`` scores; this adds the standard error.

    python benchmarks/shift_eval.py models/reference-8bins.pt 200 v1 shift-dark shift-glare shift-earth shift-textures
"""

from __future__ import annotations

import json
import sys

import numpy as np

from murso_edge.data.geometry import Camera
from murso_edge.data.scenes import load_scene
from murso_edge.data.synthetic import SPLIT_SEEDS, SyntheticDataset
from murso_edge.evaluate import predict_dataset, score_predictions
from murso_edge.runtime.predictors import open_predictor


def main() -> None:
    model, n, names = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    predict, meta = open_predictor(model, expect_bins="any")
    cam = Camera.speed().resized(meta.preprocessing.input_width, meta.preprocessing.input_height)
    for name in names:
        preset = load_scene(name)
        seed = preset.seed if preset.seed is not None else SPLIT_SEEDS["test"]
        data = SyntheticDataset(seed, n, cam, preset.scene)
        res = score_predictions(predict_dataset(predict, data, meta.preprocessing, 32))
        score = res["per_image"]["score"]
        row = {
            "scene": name,
            "seed": seed,
            "n_images": res["n_images"],
            "esa": res["esa"],
            "esa_se": float(score.std(ddof=1) / np.sqrt(len(score))),
            "e_q_deg": res["e_q_deg"],
            "e_t_rel": res["e_t_rel"],
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
