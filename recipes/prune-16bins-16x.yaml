# The 16-bin head compressed >= 16x: redundant bins deleted, then a whitened low-rank factorisation sized to a
# parameter budget of 328,000 (rank 72), then recovery fine-tuning with distillation from the unpruned model.
#   murso-edge quantize --recipe recipes/prune-16bins-16x.yaml
format_version: 2
name: prune-16bins-16x
seed: 0
model: {path: models/reference-16bins.pt, bins: 16}
eval:
  data: synthetic
  split: test
  n: 500
  shift: [{include: eval-sets/shift-synthetic.yaml}]   # the four shifted sets, 500 images each (docs/robustness.md)
calibration: calibration/synthetic-2048.yaml
stages:
  - kind: prune_bins
    redundant: true
  - kind: low_rank
    param_budget: 328000
  - kind: finetune
    images: 2400
    batch_size: 32
    optim: {name: adamw, lr: 1.0e-4, schedule: cosine, warmup_images: 160, grad_clip: 5.0}
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 1.0, pos_loss: l1, label_weight: 1.0}
latency: {runs: 30, threads: 1}
save_model: true
output: out/prune-16bins-16x
