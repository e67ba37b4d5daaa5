"""Checkpoint format of murso-edge: weights plus what later commands need to know (bins, input size, ...).

A checkpoint is untrusted input: it is always read with ``torch.load(..., weights_only=True)``, and a file that is
not a checkpoint, or whose weights do not fit the declared variant, is a :class:`UserError`, not a traceback.
Plain ``state_dict`` files (the authors' ``torch.save(model.state_dict())``) load too; their variant is inferred
from the tensor shapes and the SPEED defaults fill in the rest.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from murso_edge.errors import UserError
from murso_edge.io import atomic_write
from murso_edge.model.ursonet import MobileURSONet, ModelConfig

FORMAT = "murso-edge-checkpoint"
FORMAT_VERSION = 1
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class Preprocessing:
    """How an image becomes the network's input tensor; recorded so no command needs flags for it."""

    input_width: int = 384
    input_height: int = 240
    grayscale_to_rgb: bool = True
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    resize: str = "area"  # cv2.INTER_AREA when shrinking a full frame


@dataclass
class CheckpointMeta:
    model: ModelConfig = field(default_factory=ModelConfig)
    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    training: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["preprocessing"]["mean"] = list(self.preprocessing.mean)
        d["preprocessing"]["std"] = list(self.preprocessing.std)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CheckpointMeta:
        pre = dict(d.get("preprocessing", {}))
        for k in ("mean", "std"):
            if k in pre:
                pre[k] = tuple(pre[k])
        return cls(ModelConfig(**d.get("model", {})), Preprocessing(**pre), dict(d.get("training", {})))


def atomic_torch_save(obj: Any, path: Path | str) -> None:
    """Write to a temporary file in the same folder, then rename: a reader never sees half a checkpoint."""
    with atomic_write(path, "wb") as f:
        torch.save(obj, f)


def checkpoint_dict(model: MobileURSONet, meta: CheckpointMeta) -> dict[str, Any]:
    """The saved structure: only tensors, numbers, strings, lists and dicts (loadable with weights_only=True)."""
    meta.model = model.config
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "meta": meta.to_dict(), "state_dict": state}


def save_checkpoint(model: MobileURSONet, meta: CheckpointMeta, path: Path | str) -> None:
    atomic_torch_save(checkpoint_dict(model, meta), path)


def _infer_config(state: dict[str, torch.Tensor], path: Path) -> ModelConfig:
    w = state.get("ori.1.weight")
    if w is None or "pos.0.weight" not in state:
        raise UserError(f"{path}: not a Mobile-URSONet state_dict (no 'pos.0.weight' / 'ori.1.weight' key)")
    k = int(w.shape[0])
    if k == 4:
        return ModelConfig(bins=None)
    n = round(k ** (1 / 3))
    if n**3 != k:
        raise UserError(f"{path}: orientation head has {k} outputs, which is neither 4 nor bins^3")
    return ModelConfig(bins=n)


def load_checkpoint(path: Path | str, expect_bins: int | None | str = "any") -> tuple[MobileURSONet, CheckpointMeta]:
    """Load a murso-edge checkpoint or a plain state_dict into a Mobile-URSONet in eval mode.

    ``expect_bins`` (an int, or None for regression) makes a variant mismatch a clear error.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: checkpoint file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's input problem
        raise UserError(f"{path}: not a readable PyTorch checkpoint ({type(exc).__name__})") from None
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        try:
            meta = CheckpointMeta.from_dict(obj["meta"])
        except (TypeError, KeyError) as exc:
            raise UserError(f"{path}: malformed checkpoint metadata ({exc})") from None
        state = obj["state_dict"]
    elif isinstance(obj, dict) and all(isinstance(v, torch.Tensor) for v in obj.values()):
        state = obj
        meta = CheckpointMeta(model=_infer_config(state, path))
    else:
        raise UserError(f"{path}: not a murso-edge checkpoint nor a state_dict")
    if expect_bins != "any" and meta.model.bins != expect_bins:
        raise UserError(f"{path}: checkpoint has bins={meta.model.bins}, but bins={expect_bins} was asked for")
    model = MobileURSONet.from_config(meta.model)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "shape mismatch"
        raise UserError(f"{path}: weights do not fit bins={meta.model.bins}: {first}") from None
    model.eval()
    return model, meta
