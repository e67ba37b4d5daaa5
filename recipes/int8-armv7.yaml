# int8 post-training quantization for the Zynq-7000's Cortex-A9 through ncnn (issue 24): the int8.yaml recipe with
# symmetric int8 activations, ncnn's convention, so that the ncnn artifact carries exactly this candidate's integers
# and scales (export/backends/ncnn.py refuses an asymmetric uint8 candidate). Weights per output channel, int8
# symmetric, as in int8.yaml; the stem conv stays float (and stays fp32 in the ncnn model).
# Measured on the 2000 test images (onnxruntime): ESA 0.24351, +0.35 % (paired SE 0.41 %) vs the float model's
# 0.24267; int8.yaml's uint8 candidate scores 0.24292 on the same images, this one +0.24 % (paired SE 0.55 %) of it
# (benchmarks/paired_esa.py). Through ncnn on x86: 0.24445, +0.39 % (0.32 %) of onnxruntime (docs/deploy.md).
#   murso-edge quantize --recipe recipes/int8-armv7.yaml
#   murso-edge export --recipe recipes/int8-armv7.yaml --backend ncnn --arch armv7 --out bundle-armv7
format_version: 2
name: int8-armv7
seed: 0
model:
  path: models/reference-8bins.pt
  bins: 8
eval:
  data: synthetic
  split: test              # seed 3: never used in training or validation
  n: 2000
  shift: [{include: eval-sets/shift-synthetic.yaml, n: 200}]   # the four shifted sets (docs/robustness.md)
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: ptq
    name: int8
    weights: {dtype: int8, per_channel: true, symmetric: true}
    activations: {dtype: int8, symmetric: true}
    calibration: {method: minmax}
    keep_float: ["features.0.0"]
latency: {runs: 30, threads: 1}
output: out/int8-armv7
