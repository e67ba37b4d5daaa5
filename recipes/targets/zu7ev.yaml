# Target profile: Zynq UltraScale+ ZU7EV (e.g. ZCU104). Latency figures derived from it are ESTIMATES (see throughput.calibration).
name: zu7ev
description: "Zynq UltraScale+ ZU7EV (e.g. ZCU104)"
cpu: "4x ARM Cortex-A53 (ARMv8.0-A, 64-bit) + 2x Cortex-R5F"
cores: 4
clock_mhz: 1200
l2_bytes: 1048576        # 1024 KiB shared
ocm_bytes: 262144       # on-chip memory, 256 KiB
bram_bytes: 1437696     # PL block RAM: 312 x 36 Kb blocks (vendor table recalled in docs/reference/targets.md; UltraRAM not counted)
ddr_bytes: 2147483648
model_ddr_share: 0.25        # share of DDR the flight software grants the pose network (a default: set yours)
simd: "NEON (no sdot)"
throughput:
  fp32_gmacs: 2.27
  int8_gmacs: 3.632
  reference_clock_mhz: 1200
  calibration: "fp32: MobileNet-v2 (300 M MACs at 224x224) runs in 132 ms on a Cortex-A53 with TVM (Mobile-URSONet paper, Table II; Ultra96 ZU3EG at 1.2 GHz): 300e6 / 0.132 s = 2.27 GMAC/s. int8: ASSUMED 1.6x fp32 (ARMv8.0 NEON without sdot); not measured on a board."
# What deploys it (murso_edge/deploy_targets.py): onnxruntime's aarch64 wheel and bundle/run.py by default; ncnn
# and the static murso-run executable where the root filesystem has no Python (export --backend ncnn --arch aarch64).
deploy:
  backend: onnxruntime
  arch: aarch64
  alternatives:
    - {backend: ncnn, arch: aarch64}
sources: "Cores, L2 (A53: 1 MB) and OCM (256 KB) from ../shared/reference/targets.md; clocks and DDR sizes are vendor-table values recalled there, not re-read: override them in your own profile."
