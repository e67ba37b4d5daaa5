# Control: per-channel int8 weights with the stem conv kept float, uint8 activations: today's PTQ recipe
# (recipes/int8.yaml), trained with fake quantization. Per-channel PTQ already costs well under 1 % ESA, so this
# row shows what QAT adds (or costs) where PTQ is already good.
#   murso-edge quantize --recipe recipes/qat-int8.yaml
format_version: 2
name: qat-int8
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 500}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: ptq
    name: ptq-per-channel
    weights: {per_channel: true}
    calibration: {method: minmax}
    keep_float: ["features.0.0"]
  - kind: qat
    name: qat-per-channel
    scheme: {weights: per_channel, activations: uint8, keep_float: ["features.0.0"]}
    images: 320
    batch_size: 16
    optim: {name: adamw, lr: 1.0e-4, schedule: cosine, grad_clip: 5.0}
    freeze_observers_after_images: 160
latency: {runs: 30, threads: 1}
output: out/qat-int8
