# The pruning fine-tune, made robust (issue 25 item 4; docs/robustness.md, "Does compression change robustness? (the
# second robust release)"). recipes/robustness/prune-robust2-16bins.yaml with two changes to its fine-tune only:
#   distill.label_weight 1.0 -> 0.0   (learn from the unpruned model only, not from the labels)
#   freeze_bn_after_images 0          (keep the BatchNorm statistics the model was trained with)
# The shipped fine-tune (2,400 images of the broad scene, labels and teacher, BatchNorm in training mode) costs
# +12.2 % +/- 1.3 on 1,500 shift-dark images while it gains -2.7 % on broad; this one +0.9 % +/- 0.3 (measured there).
#   murso-edge quantize --recipe recipes/robustness/ablation/prune-robust2-16bins-distill-only.yaml
format_version: 2
name: prune-robust2-16bins-distill-only
seed: 0
model: {path: models/robust2-16bins.pt, bins: 16}
eval:
  data: synthetic
  split: test
  n: 500
  shift: [{include: eval-sets/shift-synthetic.yaml}]   # the four shifted sets, 500 images each (docs/robustness.md)
calibration: calibration/synthetic-256.yaml
stages:
  - kind: prune_bins          # the 916 redundant Euler triples of the 4,096 bins
    redundant: true
  - kind: low_rank            # Linear(1280, 3180) -> Linear(1280, 96) -> Linear(96, 3180)
    rank: 96
  - kind: finetune
    images: 2400
    batch_size: 32
    optim: {name: adamw, lr: 1.0e-4, schedule: cosine, warmup_images: 160, grad_clip: 5.0}
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 1.0, pos_loss: l1, label_weight: 0.0}   # was 1.0
    freeze_bn_after_images: 0   # was unset: BatchNorm statistics re-estimated on the fine-tune's images
latency: {runs: 30, threads: 1}
save_model: true
output: out/robustness/ablation/prune-robust2-16bins-distill-only
