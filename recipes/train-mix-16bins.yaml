# Replay fine-tune (issue 25): the broad 16-bin model (models/broad-16bins.pt), trained on the broad renderer
# alone, had lost ground on the v1 look it was first trained on (v1 test ESA worse than models/reference-16bins.pt,
# docs/robustness.md). Here half the images of the stream are drawn from the v1 preset again (data.scene_mix), the
# other half from broad, with the same SPNv2-style augmentation, so the model keeps what it learnt on broad and
# relearns v1. The validation images are the same mixture (val seed).
#   murso-edge train --recipe recipes/train-mix-16bins.yaml
name: mix-16bins
seed: 0
out_dir: runs/mix-16bins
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
  lr: 0.0002
  weight_decay: 0.01
  schedule: cosine
  warmup_images: 2000
  min_lr_ratio: 0.01
  grad_clip: 5.0
batch_size: 32
total_images: 24000
val_every_images: 5000
checkpoint_every_images: 5000
threads: 1
