# Control for the QAT table: the float model fine-tuned exactly as the qat stage fine-tunes (same images, seed,
# batch, optimiser, schedule, distillation), without quantization. Its fp32 candidate tells what the fine-tuning
# alone does to ESA, so the QAT rows can be read as quantization effects.
#   murso-edge quantize --recipe recipes/finetune-control.yaml
format_version: 2
name: finetune-control
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 500}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: finetune
    images: 320
    batch_size: 16
    optim: {name: adamw, lr: 1.0e-4, schedule: cosine, grad_clip: 5.0}
latency: {runs: 30, threads: 1}
output: out/finetune-control
