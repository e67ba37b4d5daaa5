"""The quantization recipe schema (``recipes/int8.yaml``): one typed object drives the whole stage.

Relative paths in a recipe are taken from the current working directory (run murso-edge from the project root,
as the README does).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

REFERENCE_MODEL = "models/reference-8bins.pt"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ModelRef(_Strict):
    path: str = REFERENCE_MODEL
    bins: int | None | Literal["any"] = "any"  # when set, the checkpoint must have this many bins


class EvalData(_Strict):
    data: str = "synthetic"  # or a SPEED / SPEED+ root
    split: str = "test"
    n: int | None = Field(500, ge=1)  # synthetic: images; SPEED: first n (None = all)
    batch_size: int = Field(32, ge=1)
    # synthetic only: render this seed instead of the split's own (test 3), for figures on images nobody chose
    seed: int | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _seed_is_synthetic(self) -> EvalData:
        if self.seed is not None and self.data != "synthetic":
            raise ValueError("seed: only synthetic evaluation data is rendered from a seed")
        return self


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


class EqualizeSettings(_Strict):
    enabled: bool = False
    iterations: int = Field(20, ge=1)


class QuantizeSettings(_Strict):
    weights: WeightSettings = WeightSettings()
    activations: ActivationSettings = ActivationSettings()
    calibration: CalibrationSettings = CalibrationSettings()
    equalize: EqualizeSettings = EqualizeSettings()
    bias_correction: bool = False
    float_head_outputs: bool = True  # int8 head Gemms with float outputs (no 8-bit step on the pose)
    keep_float: list[str] = []  # module paths or glob patterns (e.g. "ori.*", "features.1.*")
    opset: int = Field(17, ge=13)


class LatencySettings(_Strict):
    runs: int = Field(30, ge=30)
    warmup: int = Field(5, ge=0)
    threads: int = Field(1, ge=1)
