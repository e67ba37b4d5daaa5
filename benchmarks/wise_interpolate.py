"""Weight-space interpolation between a model and its fine-tune (WiSE-FT, Wortsman et al. 2022), scored per scene.

Tried for issue 25 before the replay fine-tune: can mixing the v1-trained reference model's weights with the
broad fine-tune's keep the v1 test ESA of the first and the shifted-set ESA of the second, without training?
Every floating tensor (weights and BatchNorm statistics) is ``(1 - alpha) * A + alpha * B``; integer buffers come
from B. Scores are on selection seeds, never the test ones: v1 and broad on the validation split (seed 1), each
shift preset on seed 1100 + its index (its test seed is 101-104).

    python benchmarks/wise_interpolate.py models/reference-8bins.pt models/broad-8bins.pt 300 0.3,0.5,0.7
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from murso_edge.data.geometry import Camera
from murso_edge.data.scenes import load_scene
from murso_edge.data.synthetic import SPLIT_SEEDS, SyntheticDataset
from murso_edge.evaluate import predict_dataset, score_predictions
from murso_edge.runtime.predictors import open_predictor

SETS = [("v1", SPLIT_SEEDS["val"]), ("broad", SPLIT_SEEDS["val"])] + [
    (name, 1101 + k) for k, name in enumerate(["shift-dark", "shift-glare", "shift-earth", "shift-textures"])
]


def interpolate(a: dict, b: dict, alpha: float) -> dict:
    return {k: v if not v.is_floating_point() else (1 - alpha) * a[k] + alpha * v for k, v in b.items()}


def main() -> None:
    path_a, path_b, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    alphas = [float(x) for x in sys.argv[4].split(",")]
    torch.set_num_threads(1)
    a = torch.load(path_a, weights_only=True, map_location="cpu")
    b = torch.load(path_b, weights_only=True, map_location="cpu")
    with tempfile.TemporaryDirectory() as tmp:
        for alpha in alphas:
            path = Path(tmp) / f"alpha{alpha}.pt"
            torch.save({**b, "state_dict": interpolate(a["state_dict"], b["state_dict"], alpha)}, path)
            predict, meta = open_predictor(str(path), expect_bins="any")
            cam = Camera.speed().resized(meta.preprocessing.input_width, meta.preprocessing.input_height)
            row: dict[str, float] = {"alpha": alpha, "n_images": n}
            for name, seed in SETS:
                res = score_predictions(
                    predict_dataset(
                        predict, SyntheticDataset(seed, n, cam, load_scene(name).scene), meta.preprocessing, 32
                    )
                )
                score = res["per_image"]["score"]
                row[name] = round(res["esa"], 4)
                row[name + "_se"] = round(float(score.std(ddof=1) / np.sqrt(len(score))), 4)
            row["mean_shift"] = round(float(np.mean([row[name] for name, _ in SETS[2:]])), 4)
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
