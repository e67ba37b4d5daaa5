"""Recipe v1's ``quantize:`` section, and its translation to the recipe v2 stage list it always meant:
fold BatchNorm -> [cross-layer equalisation] -> [bias correction] -> int8 PTQ.

Old recipes keep loading (``--set quantize.calibration.method=entropy`` keeps working): the generic recipe loader
(``pipeline/recipe.py``) hands a v1 ``quantize:`` mapping to :func:`v1_to_stages`, which knows the PTQ stages;
the generic layer does not.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from murso_edge.compress.ptq_settings import ActivationSettings, CalibrationSettings, WeightSettings


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class V1EqualizeSettings(_Strict):
    """v1 ``quantize.equalize``: on/off and iterations (the v2 ``equalize`` stage is ``compress.stages``'s
    :class:`~murso_edge.compress.stages.EqualizeSettings`, with the ReLU6 handling as a choice)."""

    enabled: bool = False
    iterations: int = Field(20, ge=1)


class QuantizeSettings(_Strict):
    """Recipe v1's ``quantize:`` section."""

    weights: WeightSettings = WeightSettings()
    activations: ActivationSettings = ActivationSettings()
    calibration: CalibrationSettings = CalibrationSettings()
    equalize: V1EqualizeSettings = V1EqualizeSettings()
    bias_correction: bool = False
    float_head_outputs: bool = True  # int8 head Gemms with float outputs (no 8-bit step on the pose)
    keep_float: list[str] = []  # module paths or glob patterns (e.g. "ori.*", "features.1.*")
    opset: int = Field(17, ge=13)


def v1_to_stages(quantize: dict[str, Any]) -> list[dict[str, Any]]:
    """The stage list a v1 ``quantize:`` section stands for (validated as v1 first, so its errors read as before;
    a :class:`pydantic.ValidationError` for the caller to word)."""
    q = QuantizeSettings.model_validate(quantize)
    stages: list[dict[str, Any]] = [{"kind": "fold_bn"}]
    if q.equalize.enabled:
        stages.append({"kind": "equalize", "iterations": q.equalize.iterations, "relu6": "to_relu"})
    if q.bias_correction:
        stages.append(
            {"kind": "bias_correction", "per_channel": q.weights.per_channel, "batch_size": q.calibration.batch_size}
        )
    stages.append(
        {
            "kind": "ptq",
            "name": "int8",
            "weights": q.weights.model_dump(),
            "activations": q.activations.model_dump(),
            "calibration": q.calibration.model_dump(),
            "float_head_outputs": q.float_head_outputs,
            "keep_float": list(q.keep_float),
            "opset": q.opset,
        }
    )
    return stages
