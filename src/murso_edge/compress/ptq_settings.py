"""The settings onnxruntime static quantization takes, shared by the ``ptq`` stage and the v1 ``quantize:``
section (``compress/recipe_v1.py``): how weights and activations are quantized and how ranges are calibrated."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class CalibrationSettings(_Strict):
    method: Literal["minmax", "percentile", "entropy"] = "minmax"
    percentile: float = Field(99.999, gt=90, le=100)
    num_bins: int = Field(2048, ge=128)  # histogram bins for percentile/entropy
    moving_average: bool = False
    batch_size: int = Field(16, ge=1)


class WeightSettings(_Strict):
    dtype: Literal["int8"] = "int8"
    per_channel: bool = True
    symmetric: Literal[True] = True


class ActivationSettings(_Strict):
    dtype: Literal["uint8", "int8"] = "uint8"
    symmetric: bool = False
