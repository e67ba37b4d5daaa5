"""Mixed precision below 8 bits (issue 26): per-layer bits chosen from measured sensitivity under an ESA and a
bytes budget, trained with the QAT stage, exported as QCDQ ONNX (and QONNX for FINN)."""
