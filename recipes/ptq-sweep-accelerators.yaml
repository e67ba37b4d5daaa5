# The PTQ side of the QAT table's two accelerator rows (docs/qat.md): every calibration method, with and without
# bias correction, for per-tensor int8 every layer (uint8 activations) and for per-tensor int8 with power-of-two
# scales (int8 symmetric activations; the calibrated scales rounded to the exponent with the least squared error on
# the calibration images: pow2_rounding mse; `up` never clips and costs far more, docs/qat.md). All on the model
# prepared as the QAT recipes prepare it: dead channels zeroed, then cross-layer equalisation (without them
# per-tensor PTQ costs ~+12 % and pow2 ~+30 % on 1000 val images). 2000 test images; ~40 min on 2 cores.
#   python benchmarks/ptq_sweep.py --recipe recipes/ptq-sweep-accelerators.yaml
format_version: 2
name: ptq-sweep-accelerators
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 2000}
calibration: calibration/synthetic-256.yaml
stages:
  - {kind: fold_bn, zero_dead_channels: true}
  - {kind: equalize}
  - {kind: ptq, name: pt-minmax, weights: {per_channel: false}, activations: {dtype: uint8, symmetric: false}, calibration: {method: minmax}}
  - {kind: ptq, name: pt-percentile, weights: {per_channel: false}, activations: {dtype: uint8, symmetric: false}, calibration: {method: percentile}}
  - {kind: ptq, name: pt-entropy, weights: {per_channel: false}, activations: {dtype: uint8, symmetric: false}, calibration: {method: entropy}}
  - {kind: ptq, name: pow2-minmax-mse, weights: {per_channel: false}, activations: {dtype: int8, symmetric: true}, power_of_two: true, calibration: {method: minmax}, pow2_rounding: mse}
  - {kind: ptq, name: pow2-percentile-mse, weights: {per_channel: false}, activations: {dtype: int8, symmetric: true}, power_of_two: true, calibration: {method: percentile}, pow2_rounding: mse}
  - {kind: ptq, name: pow2-entropy-mse, weights: {per_channel: false}, activations: {dtype: int8, symmetric: true}, power_of_two: true, calibration: {method: entropy}, pow2_rounding: mse}
  - {kind: bias_correction, per_channel: false}
  - {kind: ptq, name: pt-minmax-bc, weights: {per_channel: false}, activations: {dtype: uint8, symmetric: false}, calibration: {method: minmax}}
  - {kind: ptq, name: pt-percentile-bc, weights: {per_channel: false}, activations: {dtype: uint8, symmetric: false}, calibration: {method: percentile}}
  - {kind: ptq, name: pt-entropy-bc, weights: {per_channel: false}, activations: {dtype: uint8, symmetric: false}, calibration: {method: entropy}}
  - {kind: ptq, name: pow2-minmax-mse-bc, weights: {per_channel: false}, activations: {dtype: int8, symmetric: true}, power_of_two: true, calibration: {method: minmax}, pow2_rounding: mse}
  - {kind: ptq, name: pow2-percentile-mse-bc, weights: {per_channel: false}, activations: {dtype: int8, symmetric: true}, power_of_two: true, calibration: {method: percentile}, pow2_rounding: mse}
  - {kind: ptq, name: pow2-entropy-mse-bc, weights: {per_channel: false}, activations: {dtype: int8, symmetric: true}, power_of_two: true, calibration: {method: entropy}, pow2_rounding: mse}
latency: {runs: 30, threads: 1}
output: out/ptq-sweep-accelerators
