# Fine-tune of the released 16-bin model (models/reference-16bins.pt, stopped at 35,008 images on the v1 scene) on
# the broad renderer with SPNv2-style style augmentation (issue 25), the same recipe family as
# recipes/train-broad-8bins.yaml. Planned short (40,000 images): on the 2 shared CPU cores a 16-bin image costs
# about 1.6x an 8-bin one, and this run shares them with the 8-bin fine-tune.
#   murso-edge train --recipe recipes/train-broad-16bins.yaml
name: broad-16bins
seed: 0
out_dir: runs/broad-16bins
model:
  bins: 16
  width_mult: 1.0
  dropout: 0.2
  position_encoding: uv_logz
init:
  from_model: models/reference-16bins.pt
  orientation_head: copy
data:
  source: synthetic
  input_size: [192, 120]
  train_seed: 21           # a stream no other run saw (seeds 1-3 stay val/calib/test, 101-104 the shift sets)
  scene: broad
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
optim:
  name: adamw
  lr: 0.0004
  weight_decay: 0.01
  schedule: cosine
  warmup_images: 3000
  min_lr_ratio: 0.01
  grad_clip: 5.0
batch_size: 32
total_images: 40000
val_every_images: 10000
checkpoint_every_images: 5000
threads: 1
