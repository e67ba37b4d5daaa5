"""Which quantizers move the pose: a QAT scheme's calibrated fake-quant model with groups of quantizers switched on.

Why: before spending training on a scheme, see whether its error sits in a few layers (keep them float, re-scale
them) or is spread over the network (only training helps). This prepares the model as the QAT recipes do
(dead channels zeroed, BatchNorm folded, ReLU6-exact CLE), inserts the scheme's fake quantization, calibrates on the
recipe's 256 calibration images (min/max, then the ``mse`` exponent pass for pow2), and prints, for each group of
quantizers switched on alone or switched off alone, the mean / median change of the decoded orientation (deg) and
the mean relative change of the position against the same model in float, on ``--n`` val images.

    python benchmarks/qat_sensitivity.py --scheme pow2 --n 384
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from murso_edge.compress.stages import EqualizeSettings, FoldBnSettings, run_equalize, run_fold_bn
from murso_edge.data.preprocess import to_input
from murso_edge.data.sources import open_dataset
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.model.ursonet import decode_orientation, decode_position
from murso_edge.pipeline.base import StageContext
from murso_edge.qat.scheme import QatScheme

SCHEMES = {
    "per_tensor": QatScheme(weights="per_tensor"),
    "pow2": QatScheme(weights="per_tensor", activations="int8", pow2=True, pow2_rounding="mse"),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/reference-8bins.pt")
    ap.add_argument("--scheme", choices=sorted(SCHEMES), default="pow2")
    ap.add_argument("--n", type=int, default=384, help="val images (multiple of 32)")
    a = ap.parse_args()
    from torchao.quantization.pt2e import FakeQuantizeBase

    from murso_edge.qat.prepare import calibrate, prepare_qat_model

    model, meta = load_checkpoint(a.model)
    cal = open_dataset("synthetic", "calib", meta, 256)
    ctx = StageContext(meta=meta, seed=0, stage_dir=".", baseline=model, eval_data=None, eval_batch_size=8,
                       calibration_data=cal, evaluate_torch=None, evaluate_onnx=None)  # fmt: skip
    model = run_fold_bn(FoldBnSettings(zero_dead_channels=True), model, ctx).model
    model = run_equalize(EqualizeSettings(), model, ctx).model
    prep, _ = prepare_qat_model(model, SCHEMES[a.scheme], (ctx.pre.input_height, ctx.pre.input_width))
    calibrate(prep, list(ctx.calibration_arrays(16, "sensitivity")))
    val = open_dataset("synthetic", "val", meta, a.n)
    xs = [torch.from_numpy(np.stack([to_input(val[i].image, ctx.pre) for i in range(s, min(s + 32, a.n))]))
          for s in range(0, a.n, 32)]  # fmt: skip
    mods = dict(prep.named_modules())
    source = {}  # fake quantizer -> (op of its input, name of its input, names of its users); weights: get_attr
    for node in prep.graph.nodes:
        if node.op == "call_module" and isinstance(mods.get(node.target), FakeQuantizeBase):
            source[node.target] = (node.args[0].op, node.args[0].name, [u.name for u in node.users])

    def poses():
        q, p = [], []
        with torch.no_grad():
            for x in xs:
                pos, ori = prep(x)
                q.append(decode_orientation(ori, model.bins))
                p.append(decode_position(pos, model.config.position_encoding))
        return torch.cat(q), torch.cat(p)

    def switch(on) -> None:
        for name in source:
            mods[name].fake_quant_enabled[0] = 1 if on(name) else 0

    switch(lambda n: False)
    q0, p0 = poses()

    def score(label: str, on) -> None:
        switch(on)
        q, p = poses()
        ang = torch.rad2deg(2 * torch.arccos((q * q0).sum(1).abs().clamp(max=1)))
        rel = (p - p0).norm(dim=1) / p0.norm(dim=1)
        big = (ang > 5).sum().item()
        print(f"| {label} | {ang.mean():.3f} | {ang.median():.3f} | {big} | {1e3 * rel.mean():.3f} |", flush=True)

    def weight(n: str) -> bool:
        return source[n][0] == "get_attr"

    def src(n: str) -> str:
        return source[n][1]

    # the global pool's input and output (flatten shares the output's quantization)
    pool = {n for n in source if not weight(n) and ("pool" in src(n) or any("pool" in u for u in source[n][2]))}
    heads = {n for n in source if weight(n) and src(n).startswith(("pos", "ori"))}
    stem = {n for n in source if "features_0_0" in src(n) or src(n) in ("x", "image")}
    print(f"{a.scheme}: {len(source)} quantizers; {a.n} val images; change against the same model in float")
    print("| quantizers on | orientation mean (deg) | median (deg) | > 5 deg | position, mean relative (1e-3) |")
    print("|---|---|---|---|---|")
    score("all", lambda n: True)
    score("weights only", weight)
    score("activations only", lambda n: not weight(n))
    score(f"all but the global pool's ({len(pool)})", lambda n: n not in pool)
    score(f"all but the head weights ({len(heads)})", lambda n: n not in heads)
    score(f"all but the stem ({len(stem)})", lambda n: n not in stem)
    return 0


if __name__ == "__main__":
    sys.exit(main())
