# Issue 26 headline: parameter bytes <= 1,000,000 packed (every weight at its real bit width, as the gate counts
# it) with per-layer weight bits in {2, 3, 4, 8} chosen greedily by measured sensitivity per byte saved, then QAT
# (torchao PT2E, narrow quant_min/quant_max, distillation) and a QCDQ ONNX artifact that onnxruntime runs exactly.
# Activations int8 symmetric: zero point 0 everywhere, what FINN (export --backend qonnx) needs.
#   murso-edge sensitivity --recipe recipes/mixed-1mb.yaml --out out/sensitivity-8bins --plot docs/sensitivity.png
#   murso-edge quantize --recipe recipes/mixed-1mb.yaml
#   murso-edge gate --report out/mixed-1mb/report.json --target zu3eg --budget recipes/budgets/fpga-bram.yaml
format_version: 2
name: mixed-1mb
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 8000}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: mixed_precision
    name: mixed
    param_bytes: 1000000
    max_esa_rel: 0.03                 # checked on the validation images after QAT: details.accuracy_control.met
    scheme: {weights: per_channel, activations: int8}
    sensitivity: {n: 64}              # validation split, seed 1 (CPU: 64 images, docs/mixed-precision.md)
    sensitivity_file: out/sensitivity-8bins/sensitivity.json   # `murso-edge sensitivity --out out/sensitivity-8bins`
    calibration_images: 128
    images: 1600                      # CPU is scarce: a short schedule (docs/mixed-precision.md)
    batch_size: 16
    optim: {name: adamw, lr: 5.0e-5, schedule: cosine, grad_clip: 5.0}
    freeze_observers_after_images: 800
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 10.0, pos_loss: l1, label_weight: 0.0}
latency: {runs: 30, threads: 1}
final: mixed
output: out/mixed-1mb
