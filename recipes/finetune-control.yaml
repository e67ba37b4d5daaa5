# Control for the QAT table: the float model fine-tuned exactly as the qat stages of recipes/qat-int8.yaml,
# qat-int8-per-tensor.yaml and qat-int8-pow2.yaml fine-tune (same 4800 images, seed, batch, optimiser, schedule,
# distillation), without quantization. Its fp32 candidate tells what the fine-tuning alone does to ESA, so the QAT
# rows can be read as quantization effects.
#   murso-edge quantize --recipe recipes/finetune-control.yaml
format_version: 2
name: finetune-control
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
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 10.0, pos_loss: l1, label_weight: 1.0}
latency: {runs: 30, threads: 1}
output: out/finetune-control
