"""The training recipe schema (``recipes/train-*.yaml``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from murso_edge.data.augment import AugmentSpec
from murso_edge.data.synthetic import SPLIT_SEEDS, SceneSpec
from murso_edge.train.losses import DistillSettings


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ModelSection(_Strict):
    bins: int | None = Field(8, ge=2, le=64)
    width_mult: float = 1.0
    dropout: float = Field(0.2, ge=0, lt=1)
    position_encoding: Literal["xyz", "uv_logz"] = "xyz"


class DataSection(_Strict):
    source: Literal["synthetic", "speed"] = "synthetic"
    root: str | None = None  # SPEED root when source == speed
    input_size: tuple[int, int] = (384, 240)  # W, H
    scene: SceneSpec = SceneSpec()
    # Other scene presets mixed into the training and validation streams, name -> fraction of images (the rest use
    # ``scene``); e.g. ``{v1: 0.5}`` keeps half the images in the look the warm-start model was trained on.
    scene_mix: dict[str, float] = {}
    # A mixed scene's own augmentation (name in scene_mix -> settings), e.g. the v1 share without the style
    # randomisation, so that a v1-trained teacher (``distill``) scores images like the ones it was trained on.
    scene_augment: dict[str, AugmentSpec] = {}
    train_seed: int = SPLIT_SEEDS["train"]
    val_seed: int = SPLIT_SEEDS["val"]
    val_images: int = Field(500, ge=1)
    augment: AugmentSpec = AugmentSpec()
    workers: int = Field(1, ge=0)

    @field_validator("scene_mix")
    @classmethod
    def _mix(cls, mix: dict[str, float]) -> dict[str, float]:
        bad = {k: v for k, v in mix.items() if not 0 < v < 1}
        if bad:
            raise ValueError(f"each fraction must be in (0, 1), got {bad}")
        if sum(mix.values()) >= 1:
            raise ValueError("the fractions must sum to less than 1 (the rest of the images use data.scene)")
        from murso_edge.data.scenes import preset_fields

        for name in mix:
            preset_fields(name)  # an unknown preset is this field's error
        return mix

    @model_validator(mode="after")
    def _root_for_speed(self) -> DataSection:
        if self.source == "speed" and not self.root:
            raise ValueError("data.root is required when data.source is 'speed'")
        if self.scene_mix and self.source != "synthetic":
            raise ValueError("data.scene_mix: only a synthetic source mixes scenes")
        unknown = sorted(set(self.scene_augment) - set(self.scene_mix))
        if unknown:
            raise ValueError(f"data.scene_augment: {unknown} not in data.scene_mix {sorted(self.scene_mix)}")
        return self


class OptimSection(_Strict):
    name: Literal["sgd", "adamw"] = "sgd"
    lr: float = Field(0.01, gt=0)
    momentum: float = 0.9
    weight_decay: float = 0.0
    schedule: Literal["step", "cosine", "constant"] = "step"
    # step schedule: multiply lr by ``gamma`` at these fractions of training (paper: 30/50 and 45/50 epochs)
    milestones: list[float] = [0.6, 0.9]
    gamma: float = 0.1
    warmup_images: int = Field(0, ge=0)
    min_lr_ratio: float = Field(0.01, ge=0, le=1)
    grad_clip: float | None = 5.0


class InitSection(_Strict):
    """Warm start from a released model: its backbone and position head are copied.

    ``orientation_head``: ``copy`` needs the same bins; ``nearest_bins`` builds a head for a different bin count
    by copying, for every new bin, the row of the source bin nearest to it on SO(3) (so the new head starts with the
    source model's orientation distribution spread over the finer bins, instead of from noise); ``new`` starts the
    orientation head from scratch.
    """

    from_model: str
    orientation_head: Literal["copy", "nearest_bins", "new"] = "nearest_bins"


class DistillSection(_Strict):
    """Learning without forgetting: the model that knew scene ``scene`` (one of ``data.scene_mix``) teaches the
    images of that scene; the other images learn from their labels alone (``settings.label_weight`` weighs the
    label loss of every image). Its soft orientation distribution carries far more than the label, which is what
    replay alone lacked (docs/robustness.md, "The v1 regression")."""

    from_model: str
    scene: str
    settings: DistillSettings = DistillSettings()


class TrainRecipe(_Strict):
    name: str = "float"
    seed: int = 0
    out_dir: str = "runs/float"
    model: ModelSection = ModelSection()
    init: InitSection | None = None
    data: DataSection = DataSection()
    optim: OptimSection = OptimSection()
    batch_size: int = Field(32, ge=1)
    total_images: int = Field(500_000, ge=1)
    epoch_images: int = Field(10_200, ge=1)  # SPEED's 85 % train split: one "epoch" for logs
    beta: float = Field(1.0, ge=0)
    val_every_images: int = Field(20_000, ge=1)
    checkpoint_every_images: int = Field(5_000, ge=1)
    threads: int | None = None
    device: Literal["auto", "cpu", "cuda"] = "auto"
    channels_last: bool = True
    distill: DistillSection | None = None

    @model_validator(mode="after")
    def _distill_scene(self) -> TrainRecipe:
        if self.distill is not None and self.distill.scene not in self.data.scene_mix:
            raise ValueError(
                f"field 'distill.scene': '{self.distill.scene}' is not one of data.scene_mix "
                f"{sorted(self.data.scene_mix)}"
            )
        return self
