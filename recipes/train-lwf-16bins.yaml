# Learning without forgetting (issue 25): the broad 16-bin model (models/broad-16bins.pt) lost ground on the v1
# look it was first trained on, and replay alone (recipes/train-mix-16bins.yaml: half the images v1 again, with
# labels) did not bring it back (docs/robustness.md, "The v1 regression"). Here the v1 half is also distilled from
# the model that knew v1 (models/reference-16bins.pt: KL over its 16^3-bin distribution and L1 on its position output), and
# the v1 images get the augmentation that model was trained with, not the style randomisation, so the teacher sees
# images like its own training set. The broad half learns from its labels as before.
#   murso-edge train --recipe recipes/train-lwf-16bins.yaml
name: lwf-16bins
seed: 0
out_dir: runs/lwf-16bins
model:
  bins: 16
  width_mult: 1.0
  dropout: 0.2
  position_encoding: uv_logz
init:
  from_model: models/broad-16bins.pt
  orientation_head: copy
data:
  source: synthetic
  input_size: [192, 120]
  train_seed: 23           # a stream no other run saw (seeds 1-3 stay val/calib/test, 101-104 the shift sets)
  scene: broad
  scene_mix: {v1: 0.5}
  scene_augment:
    v1:                    # recipes/train-reference.yaml's augmentation
      rotate_probability: 0.0
      blur_probability: 0.2
      blur_sigma: [0.1, 1.0]
      jitter_probability: 0.5
  val_images: 500
  workers: 1
  augment:
    rotate_probability: 0.0
    blur_probability: 0.2
    blur_sigma: [0.1, 1.0]
    jitter_probability: 0.5
    randconv_probability: 0.3
    fourier_probability: 0.3
    histogram_probability: 0.3
distill:
  from_model: models/reference-16bins.pt
  scene: v1
  settings:
    temperature: 1.0
    ori_weight: 2.0
    pos_weight: 2.0
    pos_loss: l1
    label_weight: 1.0
optim:
  name: adamw
  lr: 0.0002
  weight_decay: 0.01
  schedule: cosine
  warmup_images: 1000
  min_lr_ratio: 0.01
  grad_clip: 5.0
batch_size: 32
total_images: 80000
val_every_images: 10000
checkpoint_every_images: 2000
threads: 1
