# Learning without forgetting, fourth round for 8 bins (issue 25): the third round (recipes/train-lwf3-8bins.yaml)
# reached 0.2725 over 6,000 v1 test images of three seeds against the 0.27 aim. This run continues from that model
# (not released, so it is read from its run folder: train rounds 2 and 3 first) with 85 % of the stream on v1 (was
# 75 %), the same pull towards the v1 teacher and the same peak rate, over 40,000 images of a new stream.
#   murso-edge train --recipe recipes/train-lwf2-8bins.yaml && murso-edge train --recipe recipes/train-lwf3-8bins.yaml \
#     && murso-edge train --recipe recipes/train-lwf4-8bins.yaml
name: lwf4-8bins
seed: 0
out_dir: runs/lwf4-8bins
model:
  bins: 8
  width_mult: 1.0
  dropout: 0.2
  position_encoding: uv_logz
init:
  from_model: runs/lwf3-8bins/model.pt
  orientation_head: copy
data:
  source: synthetic
  input_size: [192, 120]
  train_seed: 41           # a stream no other run saw (23, 31, 37: rounds 1-3; 1-3 val/calib/test, 71-72 extra test seeds, 101-104 and 1101-1104 the shift sets)
  scene: broad
  scene_mix: {v1: 0.85}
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
  from_model: models/reference-8bins.pt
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
total_images: 40000
val_every_images: 8000
checkpoint_every_images: 2000
threads: 1
