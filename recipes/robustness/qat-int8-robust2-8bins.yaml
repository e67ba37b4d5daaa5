# recipes/qat-int8.yaml on the second released robust model (issue 25 item 4; docs/robustness.md, "Does compression change
# robustness? (the second robust release)"). Recipes have no include/base, so this is a copy; what differs from the original:
#   model.path models/reference-8bins.pt -> models/robust2-8bins.pt
#   name -> qat-int8-robust2-8bins, output -> out/robustness/qat-int8-robust2-8bins
# In-domain evaluation and calibration render the model's own training scene (broad: SceneSpec in the
# checkpoint), so the in-domain figures are the broad test split, calibration the broad calib split.
#   murso-edge quantize --recipe recipes/robustness/qat-int8-robust2-8bins.yaml
# The table's run cut image counts: --set eval.n=2000 --set eval.shift.0.n=300 (docs/robustness.md).
# ---- the shipped recipe's own header:
# Control row: per-channel int8 weights with the stem conv kept float, uint8 activations: today's PTQ recipe
# (recipes/int8.yaml), trained with fake quantization. One report holds the matching PTQ twins: minmax, and
# minmax after bias correction. The float fine-tuning control with the same images and settings:
# recipes/finetune-control-distill.yaml
#   murso-edge quantize --recipe recipes/qat-int8.yaml
format_version: 2
name: qat-int8-robust2-8bins
seed: 0
model: {path: models/robust2-8bins.pt, bins: 8}
eval:
  data: synthetic
  split: test
  n: 8000   # 2000 cannot tell 1 % from 0 % (docs/qat.md)
  shift: [{include: eval-sets/shift-synthetic.yaml}]   # the four shifted sets, 500 images each (docs/robustness.md)
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
    zero_dead_channels: true        # BatchNorm variance ~0: constant in training (docs/quantization.md)
  - kind: equalize                  # cross-layer equalisation, ReLU6 kept exact on the calibration images
  - kind: ptq
    name: ptq-per-channel
    weights: {per_channel: true}
    calibration: {method: minmax}
    keep_float: ["features.0.0"]
  - kind: qat
    name: qat-per-channel
    scheme: {weights: per_channel, activations: uint8, keep_float: ["features.0.0"]}
    images: 4800                      # fine-tuning images (on-the-fly synthetic, seed 20); ~17-20 img/s on 2 cores
    batch_size: 16
    optim: {name: adamw, lr: 1.0e-5, schedule: cosine, grad_clip: 5.0}   # lr 1e-4 cost +2.8 % in float alone
    freeze_observers_after_images: 2400
    # distillation only: per-channel PTQ is already within noise of the float model, and the label loss moved the
    # QAT model further from it than quantization did (docs/qat.md, "Per-channel QAT distils only")
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 10.0, pos_loss: l1, label_weight: 0.0}
  - kind: bias_correction
    per_channel: true
  - kind: ptq
    name: ptq-per-channel-bc
    weights: {per_channel: true}
    calibration: {method: minmax}
    keep_float: ["features.0.0"]
latency: {runs: 30, threads: 1}
final: qat-per-channel
output: out/robustness/qat-int8-robust2-8bins
