"""Two checkpoints on the same images of each scene preset: both ESAs and the paired SE of their difference.

Used for the replay fine-tunes of issue 25 (recipes/train-mix-*.yaml) against the models they started from; the
preset's own seed (the test split's, 3, where it has none), as ``benchmarks/shift_eval.py`` renders:

    python benchmarks/paired_scenes.py models/broad-16bins.pt runs/mix-16bins/model.pt 500 v1 broad shift-glare

``NAME@SEED`` renders a preset on another seed (``v1@71``: 2,000 v1 images nobody chose, for a figure that must not
depend on the test seed).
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
    path_a, path_b, n, names = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:]
    (pa, meta), (pb, _) = open_predictor(path_a, expect_bins="any"), open_predictor(path_b, expect_bins="any")
    cam = Camera.speed().resized(meta.preprocessing.input_width, meta.preprocessing.input_height)
    for name in names:
        name, _, seed_text = name.partition("@")
        preset = load_scene(name)
        seed = int(seed_text) if seed_text else preset.seed if preset.seed is not None else SPLIT_SEEDS["test"]
        data = SyntheticDataset(seed, n, cam, preset.scene)
        sa = score_predictions(predict_dataset(pa, data, meta.preprocessing, 32))["per_image"]["score"]
        sb = score_predictions(predict_dataset(pb, data, meta.preprocessing, 32))["per_image"]["score"]
        d = sb - sa
        row = {
            "scene": name, "seed": seed, "n_images": len(d), "esa_a": float(sa.mean()), "esa_b": float(sb.mean()),
            "diff": float(d.mean()), "diff_se": float(d.std(ddof=1) / np.sqrt(len(d))),
            "rel": float(d.mean() / sa.mean()), "rel_se": float(d.std(ddof=1) / np.sqrt(len(d)) / sa.mean()),
            "esa_a_se": float(sa.std(ddof=1) / np.sqrt(len(sa))), "esa_b_se": float(sb.std(ddof=1) / np.sqrt(len(sb))),
        }  # fmt: skip
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
