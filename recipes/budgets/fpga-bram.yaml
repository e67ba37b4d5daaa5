# Issue 26: the weights of an FPGA dataflow design (FINN) live in the programmable logic's block RAM. `bram` is the
# target profile's bram_bytes (zu3eg 0.95 MB, zynq-7020 0.6 MB); the parameter bytes are the packed ones (every
# weight at its real bit width), as budget.graph counts a QCDQ artifact. pl_memory_bytes adds FINN's sliding-window
# line buffers (budget/line_buffers.py) to them: what the block RAM must hold beside FIFOs.
description: packed parameters within the PL block RAM, ESA degradation within 3 %
defaults:
  esa_rel_max: 0.03
  param_bytes_max: bram
  pl_memory_bytes_max: bram
