# Default deployment budget for the int8 pose network. A limit is a number (bytes, ms, ratios) or, for memory
# limits, the name of a memory of the target profile: l2, ocm, ddr or model_memory (= ddr * model_ddr_share).
# `targets:` overrides the defaults for one target. Latency limits apply to the ESTIMATED latency (see profiles).
description: ESA degradation within 1 %, weights and activations within the model's DDR share, >= 1 frame/s
defaults:
  esa_rel_max: 0.01            # (int8 - float) / float
  esa_abs_max: 0.005
  param_bytes_max: model_memory
  peak_activation_bytes_max: model_memory
  latency_ms_max: 1000         # estimated, one frame, whole CPU cluster
targets:
  zynq-7020:
    latency_ms_max: 1500
  zynq-7030:
    latency_ms_max: 1500
