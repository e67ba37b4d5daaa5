# recipes/prune-16bins.yaml on the second released robust model (issue 25 item 4; docs/robustness.md, "Does compression change
# robustness? (the second robust release)"). Recipes have no include/base, so this is a copy; what differs from the original:
#   model.path models/reference-16bins.pt -> models/robust2-16bins.pt
#     (save_model: the pruned model is out/robustness/prune-robust2-16bins/model.pt)
#   name -> prune-robust2-16bins, output -> out/robustness/prune-robust2-16bins
# In-domain evaluation and calibration render the model's own training scene (broad: SceneSpec in the
# checkpoint), so the in-domain figures are the broad test split, calibration the broad calib split.
#   murso-edge quantize --recipe recipes/robustness/prune-robust2-16bins.yaml
# The table's run cut image counts: --set eval.n=2000 --set eval.shift.0.n=300 (docs/robustness.md).
# ---- the shipped recipe's own header:
# Structured pruning of the 16-bin reference model's orientation head, then recovery fine-tuning with
# distillation from the unpruned model. Writes the pruned float model (out/prune-16bins/model.pt), shipped as
# models/reference-16bins-pruned.pt; recipes/int8-16bins-pruned.yaml quantizes it.
#   murso-edge quantize --recipe recipes/prune-16bins.yaml
format_version: 2
name: prune-robust2-16bins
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
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 1.0, pos_loss: l1, label_weight: 1.0}
latency: {runs: 30, threads: 1}
save_model: true
output: out/robustness/prune-robust2-16bins
