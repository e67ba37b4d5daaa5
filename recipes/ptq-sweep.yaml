# Every per-channel PTQ option on the same images in one run (per-channel weights, stem conv float, as
# recipes/int8.yaml): calibration methods; then the QAT recipes' float preparation (cross-layer equalisation on top
# of the dead-channel zeroing, which is exact on this model); then bias correction. Recipe v2 lets artifact stages
# branch off the working model, so one report compares them all. 2000 test images; ~15 min on 2 cores.
#   murso-edge quantize --recipe recipes/ptq-sweep.yaml      (or: python benchmarks/ptq_sweep.py)
format_version: 2
name: ptq-sweep
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 2000}
calibration: calibration/synthetic-256.yaml
stages:
  - {kind: fold_bn, zero_dead_channels: true}
  - {kind: ptq, name: minmax, calibration: {method: minmax}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: percentile, calibration: {method: percentile}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: entropy, calibration: {method: entropy}, keep_float: ["features.0.0"]}
  - kind: bias_correction
  - {kind: ptq, name: minmax-bc, calibration: {method: minmax}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: percentile-bc, calibration: {method: percentile}, keep_float: ["features.0.0"]}
output: out/ptq-sweep
