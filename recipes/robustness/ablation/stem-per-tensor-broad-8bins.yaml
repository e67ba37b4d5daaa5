# Why every-layer per-tensor PTQ costs more on shift-textures than in-domain (docs/robustness.md, broad models):
# the PTQ twin of recipes/qat-int8-per-tensor.yaml (same stages before it: the same artifact, sha256-identical),
# the same with the stem conv kept float, and per-channel weights with the stem in int8, scored on 2000 broad test
# images and the first 1500 images of shift-textures (seed 104).
#   murso-edge quantize --recipe recipes/robustness/ablation/stem-per-tensor-broad-8bins.yaml
format_version: 2
name: stem-per-tensor-broad-8bins
seed: 0
model: {path: models/broad-8bins.pt, bins: 8}
eval:
  data: synthetic
  split: test
  n: 2000
  shift: [{name: shift-textures-1500, scene: shift-textures, n: 1500}]
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
    zero_dead_channels: true
  - kind: equalize
  - kind: ptq
    name: ptq-per-tensor
    weights: {per_channel: false}
    activations: {dtype: uint8, symmetric: false}
    calibration: {method: minmax}
  - kind: ptq
    name: ptq-per-tensor-stem-float
    weights: {per_channel: false}
    activations: {dtype: uint8, symmetric: false}
    calibration: {method: minmax}
    keep_float: ["features.0.0"]
  - kind: ptq
    name: ptq-per-channel-stem-int8
    weights: {per_channel: true}
    activations: {dtype: uint8, symmetric: false}
    calibration: {method: minmax}
latency: {runs: 30, threads: 1}
output: out/robustness/stem-per-tensor-broad-8bins
