# The appearance every model, recipe, test split and calibration set used before issue 25, with the pose
# distribution of the shipped reference models (3-20 m, median 8 m): exactly the scene recorded in
# models/reference-8bins.pt and models/reference-16bins.pt. Every other field keeps its default (= v1).
description: v1 look (flat-shaded foil box, cloud-noise Earth disc, Gaussian blur and noise), reference poses
distance_min: 3.0
distance_max: 20.0
distance_median: 8.0
distance_log_sigma: 0.35
