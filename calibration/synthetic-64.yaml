# A smaller synthetic calibration set, for quick sweeps.
kind: synthetic
split: calib
n: 64
description: 64 synthetic calibration images
