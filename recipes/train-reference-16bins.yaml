# 16-bin reference model (models/reference-16bins.pt), warm-started from the 8-bin reference model:
# backbone and position head copied, the 4,096-row orientation head built by nearest-bin copy of the 8-bin head
# (every fine bin starts with the logit of its nearest coarse bin), then fine-tuned on the same synthetic scene
# as the 8-bin model with the same recipe family (AdamW, warm-up, cosine), at a lower peak lr since nothing
# starts from noise.
#   murso-edge train --recipe recipes/train-reference-16bins.yaml
name: reference-16bins
seed: 0
out_dir: runs/reference-16bins
model:
  bins: 16
  width_mult: 1.0
  dropout: 0.2
  position_encoding: uv_logz
init:
  from_model: models/reference-8bins.pt
  orientation_head: nearest_bins
data:
  source: synthetic
  input_size: [192, 120]
  train_seed: 10           # a training stream the 8-bin run never saw (seeds 1-3 stay val/calib/test)
  scene:
    distance_min: 3.0
    distance_max: 20.0
    distance_median: 8.0
    distance_log_sigma: 0.35
  val_images: 500
  workers: 1
  augment:
    rotate_probability: 0.0
    blur_probability: 0.2
    blur_sigma: [0.1, 1.0]
    jitter_probability: 0.5
optim:
  name: adamw
  lr: 0.0005
  weight_decay: 0.01
  schedule: cosine
  warmup_images: 5000
  min_lr_ratio: 0.01
  grad_clip: 5.0
batch_size: 32
# Planned at 120,000 images; on the 2 shared CPU cores the first 30,016 took 80 minutes, so the run was shortened to
# 48,000 at that point (resumed with this file: the cosine then continues from 0.31 x lr to its 1 % floor).
total_images: 48000
val_every_images: 6000
checkpoint_every_images: 5000
threads: 2
