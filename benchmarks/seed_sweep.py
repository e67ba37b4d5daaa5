"""ESA degradation of several models against the float model over several synthetic image sets, with its spread.

Why: one set of 2000 images is not enough to tell a 1 % ESA degradation from 0 %. The float model's orientation is
bimodal on a few percent of images, a flipped image moves ESA over 2000 images by ~0.65 %, and the same artifact
scored +0.3 % to +2.9 % on four sets (docs/qat.md). What a user (or an independent re-measurement on images
nobody chose) will see is a draw from that spread, so this reports, per model: the degradation on each set, the
mean over sets with its standard error, the pooled degradation over all images, the flips split off (as
``flip_split.py``), and for ``--pair A B`` the per-set difference A - B (mean and standard error: a paired
comparison, whose spread is smaller than either model's).

Each image set is rendered once and every model is run on the same pre-processed arrays.

    python benchmarks/seed_sweep.py --seeds 1 3 11 12 --n 2000 \\
        --model qat=out/qat-int8-pow2/model_qat-pow2.onnx --model ptq=out/qat-int8-pow2/model_ptq-pow2.onnx \\
        --pair qat ptq [--json sweep.json]

``--seeds``: 3 is the synthetic test split the recipes evaluate on, 1 the val split; any other seed gives images no
recipe was tuned on.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from murso_edge.data.preprocess import to_input
from murso_edge.data.sources import open_dataset
from murso_edge.errors import UserError
from murso_edge.io import atomic_write
from murso_edge.metrics.esa import esa_score
from murso_edge.runtime.predictors import open_predictor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flip_split import split  # noqa: E402


def render(meta, seed: int, n: int):
    """Pre-processed inputs and labels of ``n`` synthetic images of ``seed``, in the reference model's format."""
    ds = open_dataset("synthetic", "test", meta, n, seed)
    samples = [ds[i] for i in range(len(ds))]
    x = np.stack([to_input(s.image, meta.preprocessing) for s in samples])
    return x, np.stack([s.q for s in samples]), np.stack([s.t for s in samples]), meta.preprocessing


def scores(model: Path, x: np.ndarray, q_true: np.ndarray, t_true: np.ndarray, pre, batch: int = 32) -> np.ndarray:
    """Per-image ESA scores of ``model`` on the pre-rendered images (refused if it expects another input)."""
    predict, meta = open_predictor(model, expect_bins="any")
    if meta.preprocessing != pre:
        raise UserError(f"{model}: its pre-processing differs from the reference model's; compare like with like")
    q, t = [], []
    for s in range(0, len(x), batch):
        qb, tb = predict(x[s : s + batch])
        q.append(np.asarray(qb, np.float64))
        t.append(np.asarray(tb, np.float64))
    res = esa_score(q_true, t_true, np.concatenate(q), np.concatenate(t))
    return np.asarray(res["per_image"]["score"], dtype=np.float64)


def mean_se(v: list[float]) -> tuple[float, float]:
    a = np.asarray(v, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(len(a))) if len(a) > 1 else float("nan")


def parse_model(spec: str) -> tuple[str, Path]:
    name, sep, path = spec.partition("=")
    if not sep or not name or not path:
        raise UserError(f"--model {spec!r}: expected NAME=PATH")
    return name, Path(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", required=True, help="NAME=PATH (checkpoint, ONNX or bundle)")
    ap.add_argument("--reference", type=Path, default=Path("models/reference-8bins.pt"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 3, 11, 12])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--flip", type=float, default=0.5, help="per-image score change counted as a flip (rad)")
    ap.add_argument("--pair", nargs=2, action="append", default=[], metavar=("A", "B"), help="report A - B per set")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    try:
        models = dict(parse_model(s) for s in a.model)
        for p in a.pair:
            for name in p:
                if name not in models:
                    raise UserError(f"--pair {' '.join(p)}: no --model named {name!r}")
        per_seed: dict[int, dict] = {}
        pooled_ref, pooled = 0.0, dict.fromkeys(models, 0.0)
        _, ref_meta = open_predictor(a.reference, expect_bins="any")
        for seed in a.seeds:
            x, q, t, pre = render(ref_meta, seed, a.n)
            ref = scores(a.reference, x, q, t, pre)
            pooled_ref += ref.sum()
            row = {"float_esa": float(ref.mean()), "models": {}}
            for name, path in models.items():
                s = scores(path, x, q, t, pre)
                pooled[name] += s.sum()
                row["models"][name] = split(ref, s, a.flip) | {"esa": float(s.mean())}
            per_seed[seed] = row
            print(f"seed {seed} (float {ref.mean():.5f}): " + ", ".join(
                f"{k} {v['esa_rel_pct']:+.3f} % ({v['flips']} flips, rest {v['rest_pct']:+.3f} %)"
                for k, v in row["models"].items()), flush=True)  # fmt: skip
        summary = {}
        print(f"\n{len(a.seeds)} sets x {a.n} images; mean +/- standard error over sets, pooled over all images")
        print("| model | mean degradation | min | max | pooled | mean from the rest | mean flips |")
        print("|---|---|---|---|---|---|---|")
        for name in models:
            d = [per_seed[s]["models"][name]["esa_rel_pct"] for s in a.seeds]
            rest = [per_seed[s]["models"][name]["rest_pct"] for s in a.seeds]
            flips = [per_seed[s]["models"][name]["flips"] for s in a.seeds]
            m, se = mean_se(d)
            summary[name] = {"mean_pct": m, "se_pct": se, "min_pct": min(d), "max_pct": max(d),
                             "pooled_pct": 100 * (pooled[name] / pooled_ref - 1), "rest_mean_pct": mean_se(rest)[0],
                             "flips_mean": float(np.mean(flips))}  # fmt: skip
            r = summary[name]
            print(f"| {name} | {m:+.3f} +/- {se:.3f} % | {r['min_pct']:+.3f} % | {r['max_pct']:+.3f} % | "
                  f"{r['pooled_pct']:+.3f} % | {r['rest_mean_pct']:+.3f} % | {r['flips_mean']:.1f} |")  # fmt: skip
        pairs = {}
        for x_name, y_name in a.pair:
            diff = [float(per_seed[s]["models"][x_name]["esa_rel_pct"] - per_seed[s]["models"][y_name]["esa_rel_pct"])
                    for s in a.seeds]  # fmt: skip
            m, se = mean_se(diff)
            wins = int(sum(v <= 0 for v in diff))
            pairs[f"{x_name}-{y_name}"] = {"per_seed_pct": diff, "mean_pct": m, "se_pct": se, "sets_le": wins}
            print(f"{x_name} - {y_name}: {m:+.3f} +/- {se:.3f} points; {x_name} <= {y_name} on {wins} of {len(diff)}")
        if a.json:
            out = {"format_version": 1, "n": a.n, "seeds": a.seeds, "reference": str(a.reference),
                   "models": {k: str(v) for k, v in models.items()}, "per_seed": per_seed, "summary": summary,
                   "pairs": pairs}  # fmt: skip
            with atomic_write(a.json) as f:
                f.write(json.dumps(out, indent=1))
    except UserError as e:
        print(f"seed_sweep: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
