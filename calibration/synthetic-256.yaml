# 256 images of the seeded synthetic calibration split (seed 2; never used in training, validation or test).
# The scene (distance range, lighting) defaults to the one the model was trained on.
kind: synthetic
split: calib
n: 256
description: 256 synthetic calibration images, scene of the model's training data
