"""How the int8 cost of a low-rank orientation head depends on how its two factors are split (issue 23, item 6).

    python benchmarks/low_rank_int8.py --model models/reference-8bins.pt --calib 8 --n 500 --rank 512

The backbone runs once in float on the synthetic ``calib`` and ``test`` images; the heads are then scored on those
pooled features with int8 simulated as onnxruntime's QDQ PTQ does it (minmax ranges from the calibration images):
head inputs uint8 asymmetric per tensor, weights int8 symmetric per output channel (or per tensor), the rank-r
intermediate uint8 asymmetric per tensor (or kept float), head outputs float. Isolating the head this way shows
which choice matters; the recipe runner's onnxruntime figures (docs/pruning.md) confirm the verdict end to end.

Splits of the same product: ``balanced`` sqrt(S) on each side of the plain SVD (what ``factor_head`` does), ``S in
second`` / ``S in first`` (all singular values on one side), and ``whitened-SVD factors`` (the whitened SVD's own
``sqrt(S) V^T Sigma^-1/2``, what ``factor_head`` did before). Each row: ESA on the test images, its degradation
against the dense float head and against the same product in float, each with the paired standard error.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from murso_edge.data.preprocess import to_input
from murso_edge.data.sources import open_dataset
from murso_edge.metrics.esa import esa_score
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.model.ursonet import decode_orientation, decode_position
from murso_edge.prune.head import FeatureStats, ori_matrix
from murso_edge.prune.low_rank import balanced_factors


def pooled(model, meta, split: str, n: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    ds = open_dataset("synthetic", split, meta, n)
    feats, q, t = [], [], []
    for start in range(0, n, 32):
        samples = [ds[i] for i in range(start, min(n, start + 32))]
        x = torch.from_numpy(np.stack([to_input(s.image, meta.preprocessing) for s in samples]))
        feats.append(model.forward_features(x))
        q += [s.q for s in samples]
        t += [s.t for s in samples]
    return torch.cat(feats).double(), np.array(q), np.array(t)


def fake_act(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """uint8 asymmetric per tensor, the range widened to hold 0 (onnxruntime's MinMax calibration)."""
    lo, hi = min(lo, 0.0), max(hi, 0.0)
    scale = (hi - lo) / 255.0
    zp = round(-lo / scale)
    return (torch.clamp(torch.round(x / scale) + zp, 0, 255) - zp) * scale


def fake_weight(w: torch.Tensor, per_channel: bool) -> torch.Tensor:
    """int8 symmetric, one scale per output row (per channel) or one for the tensor."""
    m = w.abs().amax(dim=1, keepdim=True) if per_channel else w.abs().max()
    scale = m / 127.0
    return torch.round(w / scale).clamp(-127, 127) * scale


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/reference-8bins.pt")
    ap.add_argument("--calib", type=int, default=8, help="calibration images (synthetic split calib)")
    ap.add_argument("--n", type=int, default=500, help="test images (synthetic split test)")
    ap.add_argument("--rank", type=int, default=512)
    args = ap.parse_args()
    torch.set_grad_enabled(False)
    model, meta = load_checkpoint(args.model)
    fc, _, _ = pooled(model, meta, "calib", args.calib)
    fe, q_true, t_true = pooled(model, meta, "test", args.n)
    w, b = ori_matrix(model)
    wp, bp = model.pos[0].weight.double(), model.pos[0].bias.double()

    def scores(ori: torch.Tensor, pos: torch.Tensor) -> np.ndarray:
        q = decode_orientation(ori.float(), model.bins).numpy()
        t = decode_position(pos.float(), meta.model.position_encoding).numpy()
        return esa_score(q_true, t_true, q, t)["per_image"]["score"]

    def rel(s: np.ndarray, ref: np.ndarray) -> str:
        d = s - ref
        return f"{100 * d.mean() / ref.mean():+.2f} % +- {100 * d.std(ddof=1) / math.sqrt(len(d)) / ref.mean():.2f}"

    dense = scores(fe @ w.T + b, fe @ wp.T + bp)
    lo, hi = float(fc.min()), float(fc.max())
    fcq, feq = fake_act(fc, lo, hi), fake_act(fe, lo, hi)
    print(f"{args.model}: dense float ESA {dense.mean():.5f} on {args.n} test images; {args.calib} calibration images")
    stats = FeatureStats.of(fc.float())
    sq, inv_sq = stats.sqrt_and_inverse()
    r = args.rank
    u, s, vh = torch.linalg.svd(w, full_matrices=False)
    uw, sw, vhw = torch.linalg.svd(w @ sq, full_matrices=False)
    white_first, white_second = sw[:r].sqrt()[:, None] * (vhw[:r] @ inv_sq), uw[:, :r] * sw[:r].sqrt()[None, :]
    white_bias = b + (w - white_second @ white_first) @ stats.mean
    splits = {
        ("plain", "balanced"): (*balanced_factors(w, r), b),
        ("plain", "S in second"): (vh[:r].clone(), u[:, :r] * s[:r][None, :], b),
        ("plain", "S in first"): (s[:r, None] * vh[:r], u[:, :r].clone(), b),
        ("whitened", "whitened-SVD factors (before)"): (white_first, white_second, white_bias),
        ("whitened", "balanced (after)"): (*balanced_factors(white_second @ white_first, r), white_bias),
    }
    print("| SVD | split | weights | intermediate | first max/second max | ESA | vs dense float | vs own float |")
    print("|---|---|---|---|---:|---:|---:|---:|")
    pos_q = {pc: feq @ fake_weight(wp, pc).T + bp for pc in (True, False)}
    for pc in (True, False):
        dense_q = scores(feq @ fake_weight(w, pc).T + b, pos_q[pc])
        wtag = "per-channel" if pc else "per-tensor"
        print(f"| dense | - | {wtag} | - | - | {dense_q.mean():.5f} | {rel(dense_q, dense)} | {rel(dense_q, dense)} |")
        for (svd, name), (first, second, bias) in splits.items():
            own = scores(fe @ first.T @ second.T + bias, fe @ wp.T + bp)
            h_cal, h_new = fcq @ fake_weight(first, pc).T, feq @ fake_weight(first, pc).T
            ratio = float(first.abs().max() / second.abs().max())
            for inter in ("int8", "float"):
                h = fake_act(h_new, float(h_cal.min()), float(h_cal.max())) if inter == "int8" else h_new
                sc = scores(h @ fake_weight(second, pc).T + bias, pos_q[pc])
                print(
                    f"| {svd} | {name} | {wtag} | {inter} | {ratio:.2f} | {sc.mean():.5f} | {rel(sc, dense)} "
                    f"| {rel(sc, own)} |"
                )
    for (svd, name), (first, _, _) in splits.items():
        h_cal, h_new = fc @ first.T, fe @ first.T
        out = ((h_new < h_cal.min(0).values) | (h_new > h_cal.max(0).values)).double().mean()
        print(
            f"{svd} {name}: intermediate on calibration [{float(h_cal.min()):.1f}, {float(h_cal.max()):.1f}], on test "
            f"[{float(h_new.min()):.1f}, {float(h_new.max()):.1f}]; test values outside their channel's calibration "
            f"range: {100 * float(out):.1f} %"
        )


if __name__ == "__main__":
    main()
