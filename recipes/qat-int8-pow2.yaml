# DPU style: every layer int8, per-tensor symmetric weights, int8 symmetric activations, and every weight and
# activation scale a power of two (biases follow as s_in * s_w). The PTQ twin rounds onnxruntime's calibrated
# scales up to 2^k (murso_edge.qat.pow2); the QAT candidate trains with 2^k scales from the start.
#   murso-edge quantize --recipe recipes/qat-int8-pow2.yaml
#   python -m murso_edge.qat.check out/qat-int8-pow2/model_qat-pow2.onnx     # all_pow2, weight_scales_scalar, float_layers
format_version: 2
name: qat-int8-pow2
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 500}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: ptq
    name: ptq-pow2
    weights: {per_channel: false}
    activations: {dtype: int8, symmetric: true}
    calibration: {method: minmax}
    power_of_two: true
  - kind: qat
    name: qat-pow2
    scheme: {weights: per_tensor, activations: int8, pow2: true, pow2_rounding: up}
    images: 320
    batch_size: 16
    optim: {name: adamw, lr: 1.0e-4, schedule: cosine, grad_clip: 5.0}
    freeze_observers_after_images: 160
latency: {runs: 30, threads: 1}
output: out/qat-int8-pow2
