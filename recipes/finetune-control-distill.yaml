# Control for the per-channel QAT row (recipes/qat-int8.yaml): the float model fine-tuned exactly as that qat stage
# fine-tunes (same 4800 images, seed, batch, optimiser, schedule; distillation only, no label loss), without
# quantization. recipes/finetune-control.yaml is the control for the two every-layer rows (label loss on).
#   murso-edge quantize --recipe recipes/finetune-control-distill.yaml
format_version: 2
name: finetune-control-distill
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 2000}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
    zero_dead_channels: true        # BatchNorm variance ~0: constant in training (docs/quantization.md)
  - kind: equalize                  # cross-layer equalisation, ReLU6 kept exact on the calibration images
  - kind: finetune
    images: 4800
    batch_size: 16
    optim: {name: adamw, lr: 1.0e-5, schedule: cosine, grad_clip: 5.0}
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 10.0, pos_loss: l1, label_weight: 0.0}
latency: {runs: 30, threads: 1}
output: out/finetune-control-distill
