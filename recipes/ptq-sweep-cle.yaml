# recipes/ptq-sweep.yaml on the QAT recipes' float preparation: dead channels zeroed, then cross-layer equalisation
# (ReLU6 kept exact on the calibration images). Per-channel weights, stem conv float. 2000 test images.
#   python benchmarks/ptq_sweep.py --recipe recipes/ptq-sweep-cle.yaml
format_version: 2
name: ptq-sweep-cle
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 2000}
calibration: calibration/synthetic-256.yaml
stages:
  - {kind: fold_bn, zero_dead_channels: true}
  - {kind: equalize}
  - {kind: ptq, name: cle-minmax, calibration: {method: minmax}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: cle-percentile, calibration: {method: percentile}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: cle-entropy, calibration: {method: entropy}, keep_float: ["features.0.0"]}
  - kind: bias_correction
  - {kind: ptq, name: cle-minmax-bc, calibration: {method: minmax}, keep_float: ["features.0.0"]}
  - {kind: ptq, name: cle-percentile-bc, calibration: {method: percentile}, keep_float: ["features.0.0"]}
output: out/ptq-sweep-cle
