# Every PTQ option on the same images in one run: calibration methods, then bias correction (recipe v2 lets
# artifact stages branch off the working model, so one report compares them all).
#   murso-edge quantize --recipe recipes/ptq-sweep.yaml      (or: python benchmarks/ptq_sweep.py)
format_version: 2
name: ptq-sweep
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 500}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - {kind: ptq, name: minmax, calibration: {method: minmax}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: percentile, calibration: {method: percentile}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: entropy, calibration: {method: entropy}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: per-tensor, weights: {per_channel: false}, keep_float: ["features.0.0"]}
  - kind: bias_correction
  - {kind: ptq, name: minmax-bc, calibration: {method: minmax}, keep_float: ["features.0.0"]}
output: out/ptq-sweep
