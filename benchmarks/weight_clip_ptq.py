"""Whole-network weight quantization without retraining: per-channel max-abs scales against MSE-clipped ones.

Why: at 3-4 bits a max-abs scale spends codes on one outlier per channel, and the usual remedy (NNCF's and
onnxruntime's "MSE" calibration of weights) is to clip each channel at the ratio of max|w| that minimises the
weights' own squared error. Whether that helps *this* network's pose is a measurement, not a given: this script
quantizes every Conv/Linear weight of the deployable float model (BatchNorm folded) at each bit width with both
rules, activations left float, and prints the paired ESA change on validation images (seed 1).

    PYTHONPATH=src python benchmarks/weight_clip_ptq.py models/reference-8bins.pt 300 8,6,4
"""

from __future__ import annotations

import copy
import sys

import numpy as np
import torch

from murso_edge.data.sources import open_dataset
from murso_edge.mixed.stage import per_image_scores
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.qat.prepare import deployable_float
from murso_edge.sensitivity import load_images, paired, quantize_weight

RATIOS = np.linspace(0.2, 1.0, 41)  # clip points tried per channel, as fractions of max|w|


def quantize_mse(w: torch.Tensor, bits: int) -> torch.Tensor:
    """Per-output-channel symmetric narrow-range quantization at the clip ratio with the least squared error."""
    qmax = 2 ** (bits - 1) - 1
    flat = w.detach().flatten(1)
    amax = flat.abs().amax(1).clamp(min=1e-12)
    best, best_err = None, None
    for r in RATIOS:
        s = (amax * float(r) / qmax)[:, None]
        q = torch.clamp(torch.round(flat / s), -qmax, qmax) * s
        err = ((q - flat) ** 2).sum(1)
        if best is None:
            best, best_err = q.clone(), err
            continue
        better = err < best_err
        best[better] = q[better]
        best_err = torch.minimum(err, best_err)
    return best.view_as(w)


def main(path: str, n: int, bits: list[int]) -> None:
    torch.set_num_threads(1)
    model, meta = load_checkpoint(path)
    float_model = deployable_float(model).eval()
    images = load_images(open_dataset("synthetic", "val", meta, n, 1), meta.preprocessing, n)
    base = per_image_scores(float_model, images, 50)
    print(f"float ESA {base.mean():.5f} on {n} validation images (seed 1)")
    for b in bits:
        for rule, fn in (("max-abs", quantize_weight), ("mse-clip", quantize_mse)):
            m = copy.deepcopy(float_model)
            with torch.no_grad():
                for mod in m.modules():
                    if isinstance(mod, (torch.nn.Conv2d, torch.nn.Linear)):
                        mod.weight.copy_(fn(mod.weight, b))
            p = paired(base, per_image_scores(m, images, 50))
            print(f"W{b} {rule:8s}: {100 * p['esa_rel']:+.2f} % +/- {100 * p['esa_rel_se']:.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), [int(b) for b in sys.argv[3].split(",")])
