# 2,048 images of the seeded synthetic calibration split (seed 2): enough for the 1,280 x 1,280 feature covariance
# that prune_features' regression compensation and low_rank's whitening estimate (docs/pruning.md).
kind: synthetic
split: calib
n: 2048
description: 2048 synthetic calibration images, scene of the model's training data
