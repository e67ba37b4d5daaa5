# Structured pruning of the 16-bin reference model's orientation head, then recovery fine-tuning with
# distillation from the unpruned model. Writes the pruned float model (out/prune-16bins/model.pt), shipped as
# models/reference-16bins-pruned.pt; recipes/int8-16bins-pruned.yaml quantizes it.
#   murso-edge quantize --recipe recipes/prune-16bins.yaml
format_version: 2
name: prune-16bins
seed: 0
model: {path: models/reference-16bins.pt, bins: 16}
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
output: out/prune-16bins
