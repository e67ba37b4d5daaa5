# Target profile: Zynq-7000 XC7Z030 (e.g. Eye-Sat CubeSat). Latency figures derived from it are ESTIMATES (see throughput.calibration).
name: zynq-7030
description: "Zynq-7000 XC7Z030 (e.g. Eye-Sat CubeSat)"
cpu: "2x ARM Cortex-A9 (ARMv7-A, 32-bit)"
cores: 2
clock_mhz: 1000
l2_bytes: 524288        # 512 KiB shared
ocm_bytes: 262144       # on-chip memory, 256 KiB
bram_bytes: 1221120     # PL block RAM: 265 x 36 Kb blocks (vendor table recalled in docs/reference/targets.md; UltraRAM not counted)
ddr_bytes: 1073741824
model_ddr_share: 0.25        # share of DDR the flight software grants the pose network (a default: set yours)
simd: "NEON (no int8 dot product)"
throughput:
  fp32_gmacs: 1.13
  int8_gmacs: 1.808
  reference_clock_mhz: 650
  calibration: "fp32: MobileNet-v2 (300 M MACs at 224x224) runs in 265 ms on a Cortex-A9 with TVM (Mobile-URSONet paper, Table II, after Moreau et al. 2019, PYNQ-Z1 at 650 MHz): 300e6 / 0.265 s = 1.13 GMAC/s. int8: ASSUMED 1.6x fp32 (NEON 16-bit multiply-accumulate on int8 data, no dot-product instruction); not measured on a board."
# What deploys it (murso_edge/deploy_targets.py): no onnxruntime build exists for 32-bit ARM, so ncnn's int8 armv7
# NEON kernels, in the static murso-run executable (docs/deploy.md, section 3). ncnn's int8 layers take symmetric
# int8 activations: the candidate must be quantized with activations: {dtype: int8, symmetric: true}.
deploy:
  backend: ncnn
  arch: armv7
sources: "Cores, L2 (A53: 1 MB) and OCM (256 KB) from ../shared/reference/targets.md; clocks and DDR sizes are vendor-table values recalled there, not re-read: override them in your own profile."
