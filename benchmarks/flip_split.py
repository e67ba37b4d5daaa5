"""Split each model's ESA degradation against the float model into orientation "flips" and the rest.

On a few percent of images the float model's orientation distribution is bimodal (near-symmetric views of Tango);
a small change moves the decoded orientation to the other mode and that image's score jumps by up to pi. Over 2000
images one such image moves ESA by ~0.65 %, so a sub-percent comparison between two artifacts is decided by a
handful of images. This prints, per model, on the same synthetic images as the float reference: the ESA
degradation, the images whose score moved by more than ``--flip`` (count, up / down, their share of the
degradation), the share of every other image, and the mean |per-image change| of the rest (how far the model is
from the float one, image by image; much less noisy than ESA).

    python benchmarks/flip_split.py --seed 3 --n 2000 out/qat-int8/model_qat-per-channel.onnx ...

``--seed``: 3 is the synthetic test split the recipes evaluate on, 1 the val split, any other seed images no recipe
was tuned on. Models are anything ``murso-edge evaluate --model`` opens (checkpoint, ONNX, bundle).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from murso_edge.data.sources import open_dataset
from murso_edge.errors import UserError
from murso_edge.evaluate import predict_dataset, score_predictions
from murso_edge.runtime.predictors import open_predictor


def per_image_scores(model: Path, seed: int, n: int) -> np.ndarray:
    predict, meta = open_predictor(model, expect_bins="any")
    ds = open_dataset("synthetic", "test", meta, n, seed)
    preds = predict_dataset(predict, ds, meta.preprocessing, 32, progress=None)
    return np.asarray(score_predictions(preds)["per_image"]["score"], dtype=np.float64)


def split(ref: np.ndarray, s: np.ndarray, flip: float) -> dict[str, float]:
    """Degradation (%), flips (count, up, down, share %), rest (share %, mean |d|), relative to ``ref``'s sum."""
    d = s - ref
    big = np.abs(d) > flip
    total = ref.sum()
    return {
        "esa_rel_pct": 100 * (s.mean() / ref.mean() - 1),
        "flips": int(big.sum()),
        "up": int((d[big] > 0).sum()),
        "down": int((d[big] < 0).sum()),
        "flips_pct": 100 * d[big].sum() / total,
        "rest_pct": 100 * d[~big].sum() / total,
        "rest_mean_abs": float(np.abs(d[~big]).mean()) if (~big).any() else 0.0,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--reference", type=Path, default=Path("models/reference-8bins.pt"))
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--flip", type=float, default=0.5, help="per-image score change counted as a flip (rad)")
    a = ap.parse_args()
    try:
        ref = per_image_scores(a.reference, a.seed, a.n)
        print(f"float {a.reference}: ESA {ref.mean():.5f} on {a.n} synthetic images of seed {a.seed}")
        print("| model | ESA degradation | flips (up / down) | from flips | from the rest | mean abs change, rest |")
        print("|---|---|---|---|---|---|")
        for m in a.models:
            r = split(ref, per_image_scores(m, a.seed, a.n), a.flip)
            print(
                f"| {m} | {r['esa_rel_pct']:+.3f} % | {r['flips']} ({r['up']} / {r['down']}) | "
                f"{r['flips_pct']:+.3f} % | {r['rest_pct']:+.3f} % | {r['rest_mean_abs']:.5f} |",
                flush=True,
            )
    except UserError as e:
        print(f"flip_split: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
