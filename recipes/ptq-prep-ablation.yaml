# What the float preparation does for PTQ, one scheme per column: per-tensor int8 (uint8 activations, every
# layer), per-tensor with power-of-two scales (int8 activations, mse exponents), per-channel (stem float).
# Candidates before `equalize` have only the dead-channel zeroing; after it, both. Run twice for the table in
# docs/quantization.md (1000 synthetic val images, ~6 min per run on 2 cores):
#   murso-edge quantize --recipe recipes/ptq-prep-ablation.yaml
#   murso-edge quantize --recipe recipes/ptq-prep-ablation.yaml --set stages.0.zero_dead_channels=false --set output=out/ptq-prep-ablation-nodead
format_version: 2
name: ptq-prep-ablation
seed: 0
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: val, n: 1000}
calibration: calibration/synthetic-256.yaml
stages:
  - {kind: fold_bn, zero_dead_channels: true}
  - {kind: ptq, name: pt, weights: {per_channel: false}, calibration: {method: minmax}}
  - {kind: ptq, name: pow2, weights: {per_channel: false}, activations: {dtype: int8, symmetric: true}, calibration: {method: minmax}, power_of_two: true, pow2_rounding: mse}
  - {kind: ptq, name: pc, calibration: {method: minmax}, keep_float: ["features.0.0"]}
  - {kind: equalize}
  - {kind: ptq, name: pt-cle, weights: {per_channel: false}, calibration: {method: minmax}}
  - {kind: ptq, name: pow2-cle, weights: {per_channel: false}, activations: {dtype: int8, symmetric: true}, calibration: {method: minmax}, power_of_two: true, pow2_rounding: mse}
  - {kind: ptq, name: pc-cle, calibration: {method: minmax}, keep_float: ["features.0.0"]}
latency: {runs: 30, threads: 1}
output: out/ptq-prep-ablation
