# recipes/int8.yaml on the second released robust model (issue 25 item 4; docs/robustness.md, "Does compression change
# robustness? (the second robust release)"). Recipes have no include/base, so this is a copy; what differs from the original:
#   model.path models/reference-8bins.pt -> models/robust2-8bins.pt
#   name -> int8-robust2-8bins, output -> out/robustness/int8-robust2-8bins
# In-domain evaluation and calibration render the model's own training scene (broad: SceneSpec in the
# checkpoint), so the in-domain figures are the broad test split, calibration the broad calib split.
#   murso-edge quantize --recipe recipes/robustness/int8-robust2-8bins.yaml
# The table's run cut image counts: --set eval.n=2000 --set eval.shift.0.n=300 (docs/robustness.md).
# ---- the shipped recipe's own header:
# int8 post-training quantization of the shipped reference model, scored on the synthetic test split (recipe v2).
#   murso-edge quantize --recipe recipes/int8.yaml [--set stages.1.calibration.method=entropy]
format_version: 2
name: int8-robust2-8bins
seed: 0
model:
  path: models/robust2-8bins.pt
  bins: 8
eval:
  data: synthetic          # or a SPEED root folder
  split: test              # seed 3: never used in training or validation
  n: 500
  # and the four shifted sets (docs/robustness.md): 100 images each here, to keep `make demo` quick (the QAT and
  # pruning recipes score the file's 500)
  shift: [{include: eval-sets/shift-synthetic.yaml, n: 100}]
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: ptq
    name: int8
    weights: {dtype: int8, per_channel: true, symmetric: true}
    activations: {dtype: uint8, symmetric: false}
    calibration: {method: minmax}
    # The 3-channel stem conv stays float: it sees the raw normalised image, holds 0.03 % of the weights, and its
    # int8 kernel is slower than fp32 on x86 (profiled: 238 us vs 121 us per frame at 192x120).
    keep_float: ["features.0.0"]
latency: {runs: 30, threads: 1}
output: out/robustness/int8-robust2-8bins
