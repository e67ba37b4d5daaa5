"""Checkpoint format of murso-edge: weights plus what later commands need to know (bins, input size, ...).

A checkpoint is untrusted input: it is always read with ``torch.load(..., weights_only=True)``, and a file that is
not a checkpoint, or whose weights do not fit the declared variant, is a :class:`UserError`, not a traceback.
Plain ``state_dict`` files (the authors' ``torch.save(model.state_dict())``) load too; their variant is inferred
from the tensor shapes and the SPEED defaults fill in the rest.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch

from murso_edge.errors import UserError
from murso_edge.io import atomic_write
from murso_edge.model.ursonet import MobileURSONet, ModelConfig

FORMAT = "murso-edge-checkpoint"
# v2: the model config may describe a pruned head (num_features, kept_bins, ori_rank). v1 files load unchanged.
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
RESIZE_METHODS = ("area", "pil_bilinear")


@dataclass
class Preprocessing:
    """How an image becomes the network's input tensor; recorded so no command needs flags for it."""

    input_width: int = 384
    input_height: int = 240
    grayscale_to_rgb: bool = True
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    resize: str = "area"  # cv2.INTER_AREA when shrinking a full frame; "pil_bilinear": Pillow's antialiased bilinear


def authors_preprocessing() -> Preprocessing:
    """How the authors' code (possoj/Mobile-URSONet) feeds its network, the default for their plain state_dicts.

    ``transforms.Resize((384, 240))`` is (height, width): a 240-wide, 384-high tensor squashed from the 1920x1200
    frame by PIL's antialiased bilinear resize; ``ToTensor()`` values in [0, 1] with no mean/std normalisation
    (their Normalize is commented out); grey copied to 3 channels. See docs/authors-preprocessing.md.
    """
    return Preprocessing(
        input_width=240,
        input_height=384,
        grayscale_to_rgb=True,
        mean=(0.0, 0.0, 0.0),
        std=(1.0, 1.0, 1.0),
        resize="pil_bilinear",
    )


@dataclass
class CheckpointMeta:
    model: ModelConfig = field(default_factory=ModelConfig)
    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    training: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["preprocessing"]["mean"] = list(self.preprocessing.mean)
        d["preprocessing"]["std"] = list(self.preprocessing.std)
        # An unpruned model serialises exactly as in format v1 (older readers, and byte-identical artifacts).
        for k in ("num_features", "kept_bins", "ori_rank"):
            if d["model"][k] is None:
                del d["model"][k]
            elif k == "kept_bins":
                d["model"][k] = list(d["model"][k])
        return d

    @classmethod
    def from_dict(cls, d: Any) -> CheckpointMeta:
        """Parse and validate metadata read from an untrusted file; a bad field raises ``ValueError`` naming it."""
        if not isinstance(d, dict):
            raise ValueError("'meta' is not a mapping")
        model = _section(d, "model", ModelConfig)
        pre = _section(d, "preprocessing", Preprocessing)
        training = d.get("training", {})
        if not isinstance(training, dict):
            raise ValueError("field 'meta.training' is not a mapping")
        _check_model(model)
        _check_preprocessing(pre)
        return cls(model, pre, dict(training))


def _section(d: dict[str, Any], name: str, cls: type) -> Any:
    raw = d.get(name, {})
    if not isinstance(raw, dict):
        raise ValueError(f"field 'meta.{name}' is not a mapping")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"field 'meta.{name}.{unknown[0]}': unknown key")
    vals = dict(raw)
    for k in ("mean", "std", "kept_bins"):
        if k in vals and isinstance(vals[k], list):
            vals[k] = tuple(vals[k])
    return cls(**vals)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_model(m: ModelConfig) -> None:
    if m.bins is not None and (not _is_int(m.bins) or not 2 <= m.bins <= 64):
        raise ValueError(f"field 'meta.model.bins': expected null or an integer in [2, 64], got {m.bins!r}")
    if not isinstance(m.width_mult, (int, float)) or not 0.1 <= float(m.width_mult) <= 4:
        raise ValueError(f"field 'meta.model.width_mult': expected a number in [0.1, 4], got {m.width_mult!r}")
    if not isinstance(m.dropout, (int, float)) or not 0 <= float(m.dropout) < 1:
        raise ValueError(f"field 'meta.model.dropout': expected a number in [0, 1), got {m.dropout!r}")
    if m.position_encoding not in ("xyz", "uv_logz"):
        raise ValueError(
            f"field 'meta.model.position_encoding': expected 'xyz' or 'uv_logz', got {m.position_encoding!r}"
        )
    for name in ("num_features", "ori_rank"):
        v = getattr(m, name)
        if v is not None and (not _is_int(v) or v < 1):
            raise ValueError(f"field 'meta.model.{name}': expected null or a positive integer, got {v!r}")
    if m.kept_bins is not None:
        if m.bins is None or not all(_is_int(i) for i in m.kept_bins):
            raise ValueError(
                "field 'meta.model.kept_bins': expected integer bin indices of a soft-classification model"
            )
        try:
            m.orientation_bins()
        except ValueError as exc:
            raise ValueError(f"field 'meta.model.kept_bins': {exc}") from None


def _check_preprocessing(p: Preprocessing) -> None:
    for name in ("input_width", "input_height"):
        v = getattr(p, name)
        if not _is_int(v) or not 8 <= v <= 8192:
            raise ValueError(f"field 'meta.preprocessing.{name}': expected an integer in [8, 8192], got {v!r}")
    for name in ("mean", "std"):
        v = getattr(p, name)
        if not (
            isinstance(v, tuple) and len(v) == 3 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)
        ):
            raise ValueError(f"field 'meta.preprocessing.{name}': expected three finite numbers, got {v!r}")
    if any(float(x) <= 0 for x in p.std):
        raise ValueError("field 'meta.preprocessing.std': every value must be > 0")
    if p.resize not in RESIZE_METHODS:
        raise ValueError(f"field 'meta.preprocessing.resize': expected one of {RESIZE_METHODS}, got {p.resize!r}")
    if not isinstance(p.grayscale_to_rgb, bool):
        raise ValueError("field 'meta.preprocessing.grayscale_to_rgb': expected true or false")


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
    """The variant of a plain state_dict, from its tensor shapes (a pruned head needs murso-edge's metadata)."""
    w = state.get("ori.1.weight")
    pw = state.get("pos.0.weight")
    if w is None or pw is None or w.ndim != 2 or pw.ndim != 2:
        raise UserError(f"{path}: not a Mobile-URSONet state_dict (no 2-D 'pos.0.weight' / 'ori.1.weight' key)")
    last = state.get("ori.2.weight")
    rank = None
    if last is not None:  # a low-rank head: ori.1 (r, F) without bias, ori.2 (K, r)
        rank, w = int(state["ori.1.weight"].shape[0]), last
    feat = int(pw.shape[1])
    num_features = None if feat == 1280 else feat
    k = int(w.shape[0])
    if k == 4:
        return ModelConfig(bins=None, num_features=num_features, ori_rank=rank)
    n = round(k ** (1 / 3))
    if n**3 != k:
        raise UserError(
            f"{path}: orientation head has {k} outputs, which is neither 4 nor bins^3 (a pruned head's kept bins "
            "are only known from a murso-edge checkpoint)"
        )
    return ModelConfig(bins=n, num_features=num_features, ori_rank=rank)


def _state_dict(obj: dict[str, Any], path: Path) -> dict[str, torch.Tensor]:
    state = obj.get("state_dict")
    if not isinstance(state, dict) or not state:
        raise UserError(f"{path}: field 'state_dict': missing or not a mapping of tensors")
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            raise UserError(f"{path}: field 'state_dict.{k}': not a tensor")
    return state


def check_finite(state: dict[str, torch.Tensor], path: Path | str) -> None:
    """Refuse NaN/Inf weights: they would only surface later as a linear-algebra error or a NaN score."""
    for k, v in state.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise UserError(f"{path}: field 'state_dict.{k}': holds NaN or Inf values")


def load_checkpoint(path: Path | str, expect_bins: int | None | str = "any") -> tuple[MobileURSONet, CheckpointMeta]:
    """Load a murso-edge checkpoint or a plain state_dict into a Mobile-URSONet in eval mode.

    ``expect_bins`` (an int, or None for regression) makes a variant mismatch a clear error.
    """
    from murso_edge.io import note_input

    path = Path(path)
    note_input(path)
    if not path.is_file():
        raise UserError(f"{path}: checkpoint file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's input problem
        raise UserError(f"{path}: not a readable PyTorch checkpoint ({type(exc).__name__})") from None
    model, meta = model_from_object(obj, path)
    if expect_bins != "any" and meta.model.bins != expect_bins:
        raise UserError(f"{path}: checkpoint has bins={meta.model.bins}, but bins={expect_bins} was asked for")
    model.eval()
    return model, meta


def model_from_object(obj: Any, path: Path) -> tuple[MobileURSONet, CheckpointMeta]:
    """Build the model a loaded checkpoint object describes (murso-edge format v1/v2, or a plain state_dict)."""
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        version = obj.get("format_version")
        if version not in READABLE_VERSIONS:
            raise UserError(f"{path}: field 'format_version': {version!r} is not one of {READABLE_VERSIONS}")
        try:
            meta = CheckpointMeta.from_dict(obj.get("meta"))
        except (TypeError, ValueError) as exc:
            raise UserError(f"{path}: malformed checkpoint metadata: {str(exc).splitlines()[0]}") from None
        state = _state_dict(obj, path)
    elif isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        state = obj
        # the authors' code feeds a plain state_dict 384-high, 240-wide [0, 1] tensors (issue 10, item 9)
        meta = CheckpointMeta(model=_infer_config(state, path), preprocessing=authors_preprocessing())
    else:
        raise UserError(f"{path}: not a murso-edge checkpoint nor a state_dict")
    check_finite(state, path)
    try:
        model = MobileURSONet.from_config(meta.model)
    except ValueError as exc:
        raise UserError(f"{path}: field 'meta.model': {exc}") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "shape mismatch"
        more = [ln.strip() for ln in str(exc).splitlines()[1:2]]
        raise UserError(
            f"{path}: weights do not fit the declared model (bins={meta.model.bins}): {first} {' '.join(more)}".strip()
        ) from None
    return model, meta
