# Issue 26, the second headline recipe: prune the orientation head first, then spend the 1,000,000 packed bytes on
# fewer weights. mixed-1mb.yaml puts the 2.88 M weights of the unpruned 8-bin model at 2.4 bits on average
# (66 % of them at 2 bits, the 655 k of the orientation head among them); the same budget over the pruned model's
# 2.20 M weights (docs/pruning.md: redundant bins, 768 features with regression, whitened rank 128: +1.7 % float
# on 256 calibration images, no fine-tune) allows about 3.1 bits on average.
#   murso-edge quantize --recipe recipes/mixed-1mb-pruned.yaml      # ~50 min on 2 cores: 8,000 test images +13.8 % (docs)
#   murso-edge gate --report out/mixed-1mb-pruned/report.json --target zu3eg --budget recipes/budgets/fpga-bram.yaml
format_version: 2
name: mixed-1mb-pruned
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 8000, after_stages: false}   # the fp32 candidate scores the pruned model
calibration: calibration/synthetic-2048.yaml
stages:
  - kind: prune_bins
    redundant: true
  - kind: prune_features
    keep: 768
    importance: l2
    compensate: regression
  - kind: low_rank
    rank: 128
    whiten: true
  - kind: mixed_precision
    name: mixed
    param_bytes: 1000000
    max_esa_rel: 0.03                 # checked on the validation images after QAT: details.accuracy_control.met
    scheme: {weights: per_channel, activations: int8}
    sensitivity: {n: 64}              # of the pruned model, validation split, seed 1
    calibration_images: 128
    images: 32000                     # 1,600 gave +22.6 %, 8,000 +16.0 % (docs/mixed-precision.md); ~35 min on 2 idle cores
    batch_size: 16
    optim: {name: adamw, lr: 5.0e-5, schedule: cosine, grad_clip: 5.0}
    freeze_observers_after_images: 16000
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 10.0, pos_loss: l1, label_weight: 0.0}
latency: {runs: 30, threads: 1}
final: mixed
output: out/mixed-1mb-pruned
