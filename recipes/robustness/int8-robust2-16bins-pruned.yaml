# recipes/int8-16bins-pruned.yaml on the second released robust model (issue 25 item 4;
# docs/robustness.md, "Does compression change
# robustness? (the second robust release)"). Recipes have no include/base, so this is a copy; what differs from the original:
#   model.path models/reference-16bins-pruned.pt -> out/robustness/prune-robust2-16bins/model.pt
#     (written by recipes/robustness/prune-robust2-16bins.yaml)
#   name -> int8-robust2-16bins-pruned, output -> out/robustness/int8-robust2-16bins-pruned
# In-domain evaluation and calibration render the model's own training scene (broad: SceneSpec in the
# checkpoint), so the in-domain figures are the broad test split, calibration the broad calib split.
#   murso-edge quantize --recipe recipes/robustness/int8-robust2-16bins-pruned.yaml
# The table's run cut image counts: --set eval.n=2000 --set eval.shift.0.n=300 (docs/robustness.md).
# ---- the shipped recipe's own header:
# int8 PTQ of the pruned, fine-tuned 16-bin model (made by recipes/prune-16bins.yaml): the 16-bin model's accuracy
# in less than the 8-bin int8 model's memory.
#   murso-edge quantize --recipe recipes/int8-16bins-pruned.yaml
#   murso-edge gate --report out/int8-16bins-pruned/report.json --target zu3eg
format_version: 2
name: int8-robust2-16bins-pruned
seed: 0
model: {path: out/robustness/prune-robust2-16bins/model.pt, bins: 16}
eval:
  data: synthetic
  split: test
  n: 500
  shift: [{include: eval-sets/shift-synthetic.yaml}]   # the four shifted sets, 500 images each (docs/robustness.md)
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: ptq
    name: int8
    weights: {dtype: int8, per_channel: true, symmetric: true}
    activations: {dtype: uint8, symmetric: false}
    calibration: {method: minmax}
    keep_float: ["features.0.0"]
latency: {runs: 30, threads: 1}
output: out/robustness/int8-robust2-16bins-pruned
