# Issue 26, the ESA-first point: no bytes budget; lower per-layer weight bits greedily (cheapest predicted ESA per
# byte saved) while the predicted (pre-QAT) change stays within 3 %, then QAT. Zero points 0 (FINN).
#   murso-edge quantize --recipe recipes/mixed-esa3.yaml
# Measured (docs/mixed-precision.md, 2,000 test images, the stage's own sensitivity: --set
# stages.0.sensitivity_file=null): 29 layers below 8 bits, 1,632,192 B packed, ESA +4.97 % +/- 1.24 after QAT.
format_version: 2
name: mixed-esa3
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 8000}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: mixed_precision
    name: mixed
    max_esa_rel: 0.03                 # no bytes budget: lower while the predicted change stays within 3 %
    scheme: {weights: per_channel, activations: int8}
    sensitivity: {n: 64}              # validation split, seed 1 (CPU: 64 images, docs/mixed-precision.md)
    sensitivity_file: out/sensitivity-8bins/sensitivity.json   # `murso-edge sensitivity --out out/sensitivity-8bins`
    calibration_images: 128
    images: 800                       # CPU is scarce: a short schedule (docs/mixed-precision.md)
    batch_size: 16
    optim: {name: adamw, lr: 5.0e-5, schedule: cosine, grad_clip: 5.0}
    freeze_observers_after_images: 400
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 10.0, pos_loss: l1, label_weight: 0.0}
latency: {runs: 30, threads: 1}
final: mixed
output: out/mixed-esa3
