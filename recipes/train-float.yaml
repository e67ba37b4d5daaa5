# The Mobile-URSONet paper's recipe, for users who start from ImageNet weights (not available offline here)
# or train on a GPU: SGD momentum 0.9, batch 32, 384x240, lr 0.01 for 30 epochs, 0.001 for 15, 0.0001 for 5
# (steps at 60 % and 90 % of 50 epochs of the 10,200-image SPEED train split), roll augmentation +-25 deg on half
# the images, Gaussian blur (kernel 5, sigma 0.1-2), brightness/contrast jitter 0.2, dropout 0.2.
# Point data.source/root at a SPEED folder to train on SPEED itself.
name: paper-float
seed: 0
out_dir: runs/paper-float
model:
  bins: 8
  position_encoding: xyz     # the authors' raw-t position head
data:
  source: synthetic
  input_size: [384, 240]
  augment:
    rotate_probability: 0.5
    rotate_max_deg: 25
    blur_probability: 0.5
    blur_sigma: [0.1, 2.0]
    jitter_probability: 0.5
    brightness: 0.2
    contrast: 0.2
optim:
  name: sgd
  lr: 0.01
  momentum: 0.9
  schedule: step
  milestones: [0.6, 0.9]
  gamma: 0.1
batch_size: 32
total_images: 510000        # 50 epochs x 10,200
epoch_images: 10200
val_every_images: 10200
checkpoint_every_images: 10200
