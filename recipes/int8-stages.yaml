# An explicit stage list: fold BatchNorm, bias correction against per-channel weight rounding, then PTQ.
#   murso-edge quantize --recipe recipes/int8-stages.yaml
format_version: 2
name: int8-bias-corrected
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 500}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: bias_correction
    per_channel: true
  - kind: ptq
    name: int8
    weights: {per_channel: true}
    calibration: {method: minmax}
    keep_float: ["features.0.0"]
output: out/int8-stages
