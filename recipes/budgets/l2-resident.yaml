# A tight budget: the whole int8 network (weights) must stay in the shared L2 cache and run at >= 10 frames/s.
description: weights resident in L2, >= 10 frames/s estimated
defaults:
  esa_rel_max: 0.01
  esa_abs_max: 0.005
  param_bytes_max: l2
  peak_activation_bytes_max: l2
  latency_ms_max: 100
