# Fine-tune of the shipped 8-bin model (models/reference-8bins.pt) on the broad renderer (issue 25): the same
# network and poses (3-20 m, 192x120), the `broad` scene preset (textured materials, three Earth generators, stars,
# grazing/back-lit Sun, bloom and flare, defocus/motion blur, exposure, shot/read noise, hot pixels, gamma, JPEG)
# and SPNv2-style image augmentation (random convolution, Fourier amplitude mixing, histogram remapping). The
# shift presets (shift-dark, shift-glare, shift-earth, shift-textures) are held out of this training scene on some
# axis each; evaluate on them with `murso-edge evaluate --scene NAME`.
#   murso-edge train --recipe recipes/train-broad-8bins.yaml
name: broad-8bins
seed: 0
out_dir: runs/broad-8bins
model:
  bins: 8
  width_mult: 1.0
  dropout: 0.2
  position_encoding: uv_logz
init:
  from_model: models/reference-8bins.pt
  orientation_head: copy
data:
  source: synthetic
  input_size: [192, 120]
  train_seed: 20           # a stream neither reference run saw (seeds 1-3 stay val/calib/test, 101-104 the shift sets)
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
  lr: 0.0005
  weight_decay: 0.01
  schedule: cosine
  warmup_images: 5000
  min_lr_ratio: 0.01
  grad_clip: 5.0
batch_size: 32
# Planned at 200,000 images; at 90,016 (validation ESA 0.582 on 500 broad images, falling ~0.01 per 10k) the run was
# shortened to 140,000 so that its cosine tail fits the shared cores (resumed with this file: the cosine then
# continues from 0.30 x lr to its 1 % floor over the last 50,000 images).
total_images: 140000
val_every_images: 10000
checkpoint_every_images: 5000
threads: 1           # 2 until 90,016 images; 1 since, on cores shared with other work (2 threads spun)
