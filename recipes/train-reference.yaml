# From-scratch recipe used for the shipped reference model (models/reference-8bins.pt).
# No ImageNet weights exist offline, so: AdamW with warm-up and cosine decay (SGD at 0.01 from scratch did not
# move the orientation loss in a prior experiment), rendered-on-the-fly synthetic data, 192x120 input (what 2 CPU
# cores allow: ~45 img/s), distances narrowed to 3-20 m (median 8 m) because at 192x120 a target beyond 20 m
# spans fewer than 11 pixels. The evaluation splits of the later recipes use the same scene.
name: reference-8bins
seed: 0
out_dir: runs/reference-8bins
model:
  bins: 8
  width_mult: 1.0
  dropout: 0.2
  position_encoding: uv_logz
data:
  source: synthetic
  input_size: [192, 120]
  scene:
    distance_min: 3.0
    distance_max: 20.0
    distance_median: 8.0
    distance_log_sigma: 0.35
  val_images: 500
  workers: 1
  augment:
    rotate_probability: 0.0   # the renderer already samples orientation uniformly on SO(3)
    blur_probability: 0.2
    blur_sigma: [0.1, 1.0]
    jitter_probability: 0.5
optim:
  name: adamw
  lr: 0.002
  weight_decay: 0.01
  schedule: cosine
  warmup_images: 10000
  min_lr_ratio: 0.01
  grad_clip: 5.0
batch_size: 32
total_images: 700000
val_every_images: 25000
checkpoint_every_images: 5000
threads: 2
