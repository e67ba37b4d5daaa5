# Learning without forgetting, second round for 16 bins (issue 25): the first round (recipes/train-lwf-16bins.yaml,
# released as models/robust-16bins.pt) came to 0.2480 over 6,000 v1 test images of three seeds against the 0.24 aim,
# its mixed validation ESA still falling at the end. This run continues from it with 65 % of the stream on v1 (was
# 50 %), a stronger pull towards the v1 teacher (weights 3, were 2) and half the peak rate, over 56,000 images of a
# new stream: what the 8-bin model's second round did (recipes/train-lwf2-8bins.yaml, -4.9 % on v1).
#   murso-edge train --recipe recipes/train-lwf2-16bins.yaml
name: lwf2-16bins
seed: 0
out_dir: runs/lwf2-16bins
model:
  bins: 16
  width_mult: 1.0
  dropout: 0.2
  position_encoding: uv_logz
init:
  from_model: models/robust-16bins.pt
  orientation_head: copy
data:
  source: synthetic
  input_size: [192, 120]
  train_seed: 47           # a stream no other run saw (23: round 1; 1-3 val/calib/test, 71-72 extra test seeds, 101-104 and 1101-1104 the shift sets)
  scene: broad
  scene_mix: {v1: 0.65}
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
    ori_weight: 3.0
    pos_weight: 3.0
    pos_loss: l1
    label_weight: 1.0
optim:
  name: adamw
  lr: 0.0001
  weight_decay: 0.01
  schedule: cosine
  warmup_images: 1000
  min_lr_ratio: 0.01
  grad_clip: 5.0
batch_size: 32
total_images: 56000
val_every_images: 8000
checkpoint_every_images: 2000
threads: 1
