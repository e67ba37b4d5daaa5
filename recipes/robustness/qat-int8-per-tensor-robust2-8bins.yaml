# recipes/qat-int8-per-tensor.yaml on the second released robust model (issue 25 item 4; docs/robustness.md, "Does
# compression change robustness? (the second robust release)"). Recipes have no include/base, so this is a copy; what
# differs from the original:
#   model.path models/reference-8bins.pt -> models/robust2-8bins.pt
#   name -> qat-int8-per-tensor-robust2-8bins, output -> out/robustness/qat-int8-per-tensor-robust2-8bins
# In-domain evaluation and calibration render the model's own training scene (broad: SceneSpec in the
# checkpoint), so the in-domain figures are the broad test split, calibration the broad calib split.
#   murso-edge quantize --recipe recipes/robustness/qat-int8-per-tensor-robust2-8bins.yaml
# The table's run cut image counts: --set eval.n=2000 --set eval.shift.0.n=300 (docs/robustness.md).
# ---- the shipped recipe's own header:
# Every layer int8 (stem and both heads included), per-tensor symmetric weights, uint8 asymmetric activations:
# what integer accelerators in the fabric run. One report holds the matching PTQ twins (minmax, and minmax after
# bias correction: the best of recipes/ptq-sweep-accelerators.yaml for this scheme) and the QAT candidate.
# Float fine-tuning control with the same images and settings: recipes/finetune-control.yaml
#   murso-edge quantize --recipe recipes/qat-int8-per-tensor.yaml
#   python -m murso_edge.qat.check out/qat-int8-per-tensor/model_qat-per-tensor.onnx
format_version: 2
name: qat-int8-per-tensor-robust2-8bins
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
    name: ptq-per-tensor
    weights: {per_channel: false}
    activations: {dtype: uint8, symmetric: false}
    calibration: {method: minmax}
  - kind: qat
    name: qat-per-tensor
    scheme: {weights: per_tensor, activations: uint8}
    images: 4800                      # fine-tuning images (on-the-fly synthetic, seed 20); ~17-20 img/s on 2 cores
    batch_size: 16
    optim: {name: adamw, lr: 1.0e-5, schedule: cosine, grad_clip: 5.0}
    freeze_observers_after_images: 2400
    distill: {temperature: 1.0, ori_weight: 1.0, pos_weight: 10.0, pos_loss: l1, label_weight: 1.0}
  - kind: bias_correction
    per_channel: false
  - kind: ptq
    name: ptq-per-tensor-bc
    weights: {per_channel: false}
    activations: {dtype: uint8, symmetric: false}
    calibration: {method: minmax}
latency: {runs: 30, threads: 1}
final: qat-per-tensor
output: out/robustness/qat-int8-per-tensor-robust2-8bins
