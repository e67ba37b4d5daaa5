# Issue 26, the third headline recipe: prune the backbone too, so that the 1,000,000 packed bytes hold ~4-bit
# weights instead of ~3-bit ones. mixed-1mb-pruned.yaml spends the budget on 2.17 M weights (3.1 bits on average:
# +13.8 % on 8,000 test images). Here: the redundant bins, a whitened rank-128 orientation head, and half the
# expansion channels of blocks 12-16 (which hold 1.4 M of the backbone's 1.8 M weights; the blocks' input and output
# widths, so the residual additions, stay), then a distillation fine-tune (BatchNorm frozen) to win back what the
# channels carried, then the mixed-precision search and a long QAT (48,000 images) on 1.65 M weights.
#   murso-edge quantize --recipe recipes/mixed-1mb-backbone.yaml   # ~58 min on 2 cores (1 thread per stage):
#       998,056 packed B, +5.8 % on 8,000 test images (pruned float +2.7 %): the 3 % headline is not met
#       (docs/mixed-precision.md, run 8)
#   murso-edge gate --report out/mixed-1mb-backbone/report.json --target zu3eg --budget recipes/budgets/fpga-bram.yaml
format_version: 2
name: mixed-1mb-backbone
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 8000, after_stages: false}   # the fp32 candidate scores the fine-tuned pruned model
calibration: calibration/synthetic-2048.yaml
stages:
  - kind: prune_bins
    redundant: true
  - kind: low_rank
    rank: 128
    whiten: true
  - kind: prune_channels
    blocks: [12, 13, 14, 15, 16]      # 17 (160 -> 320, no residual) is the costly one: kept whole
    keep: 0.5                         # 576 -> 288, 960 -> 480 expansion channels
    importance: activation
    compensate: regression            # least squares from the kept channels: +17.4 % before fine-tuning, mean +161 %
  - kind: finetune
    threads: 1                        # pinned: the same numbers on any core count
    images: 48000
    batch_size: 32
    freeze_bn_after_images: 0         # BatchNorm statistics frozen: the better float model (run 6: +2.56 %)
    optim: {name: adamw, lr: 1.0e-4, schedule: cosine, warmup_images: 1000, grad_clip: 5.0}
    data: {train_seed: 21}            # not the QAT's images (seed 20)
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 1.0, pos_loss: l1, label_weight: 1.0}
  - kind: mixed_precision
    name: mixed
    threads: 1
    param_bytes: 1000000
    max_esa_rel: 0.03                 # checked on the validation images after QAT: details.accuracy_control.met
    scheme: {weights: per_channel, activations: int8}
    sensitivity: {n: 256}             # of the pruned, fine-tuned model, validation split, seed 1
    calibration_images: 128
    images: 48000                     # 16,000 gave +7.6 % on the test images (docs/mixed-precision.md, runs 6-9)
    batch_size: 16
    optim: {name: adamw, lr: 5.0e-5, schedule: cosine, grad_clip: 5.0}
    freeze_observers_after_images: 24000
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 10.0, pos_loss: l1, label_weight: 0.0}
latency: {runs: 30, threads: 1}
final: mixed
output: out/mixed-1mb-backbone
