"""Checkpoint format of murso-edge: weights plus what later commands need to know (bins, input size, ...).

A checkpoint is untrusted input: it is always read with ``torch.load(..., weights_only=True)``, and a file that is
not a checkpoint, or whose weights do not fit the declared variant, is a :class:`UserError`, not a traceback.
Plain ``state_dict`` files (the authors' ``torch.save(model.state_dict())``) load too; their variant is inferred
from the tensor shapes and the SPEED defaults fill in the rest.
"""

from __future__ import annotations

import difflib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from murso_edge.errors import UserError
from murso_edge.io import atomic_write
from murso_edge.model.mobilenet_v2 import default_hidden_channels
from murso_edge.model.orientation import OrientationBins
from murso_edge.model.ursonet import MobileURSONet, ModelConfig

FORMAT = "murso-edge-checkpoint"
# v2: the model config may describe a pruned head (num_features, kept_bins, ori_rank). v1 files load unchanged.
# v3: it may also give the backbone's expansion widths (hidden_channels, after prune_channels); written only by such
# a model, so every other checkpoint stays v2, byte for byte as before.
FORMAT_VERSION = 2
FORMAT_VERSION_HIDDEN = 3
READABLE_VERSIONS = (1, 2, 3)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
RESIZE_METHODS = ("area", "pil_bilinear")
# train_state: the optimiser and RNG state of a resumable training checkpoint (last.pt)
TOP_LEVEL_KEYS = ("format", "format_version", "meta", "state_dict", "train_state")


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
        for k in ("num_features", "kept_bins", "ori_rank", "hidden_channels"):
            if d["model"][k] is None:
                del d["model"][k]
            elif k in ("kept_bins", "hidden_channels"):
                d["model"][k] = list(d["model"][k])
        return d

    @classmethod
    def from_dict(cls, d: Any) -> CheckpointMeta:
        """Parse and validate metadata read from an untrusted file; a bad field raises ``ValueError`` naming it.

        The schema (:class:`MetaSchema`) refuses unknown or misspelt sections and keys and wrong types: a
        ``preprocesing`` typo would otherwise run the model on the default 384x240 input without a word.
        """
        try:
            s = MetaSchema.model_validate(d)
        except ValidationError as err:
            raise ValueError(_schema_error(err)) from None
        m, p = s.model, s.preprocessing
        kept = None if m.kept_bins is None else tuple(m.kept_bins)
        hidden = None if m.hidden_channels is None else tuple(m.hidden_channels)
        model = ModelConfig(
            m.bins, m.width_mult, m.dropout, m.position_encoding, m.num_features, kept, m.ori_rank, hidden
        )
        pre = Preprocessing(p.input_width, p.input_height, p.grayscale_to_rgb, tuple(p.mean), tuple(p.std), p.resize)
        return cls(model, pre, dict(d.get("training") or {}))


# ------------------------------------------------------------------------------------------- the metadata schema


class _Section(BaseModel):
    """Strict: no unknown keys, no coercion (``"384"`` is not an integer, ``1`` is not ``true``), finite numbers."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


PositiveInt = Annotated[int, Field(ge=1)]
Triple = Annotated[list[float], Field(min_length=3, max_length=3)]


class ModelSchema(_Section):
    """``meta.model``: mirrors :class:`~murso_edge.model.ursonet.ModelConfig` (a test keeps the two in step).

    Defaults where murso-edge itself leaves a key out (an unpruned head has no ``num_features``, ``kept_bins``,
    ``ori_rank``) or where older files do; the weights' shapes are checked against the result when loading."""

    bins: Annotated[int, Field(ge=2, le=64)] | None = 8
    width_mult: float = Field(1.0, ge=0.1, le=4)
    dropout: float = Field(0.2, ge=0, lt=1)
    position_encoding: Literal["xyz", "uv_logz"] = "xyz"
    num_features: PositiveInt | None = None
    kept_bins: list[Annotated[int, Field(ge=0)]] | None = None
    ori_rank: PositiveInt | None = None
    hidden_channels: list[PositiveInt] | None = None

    @model_validator(mode="after")
    def _hidden_fit(self) -> ModelSchema:
        if self.hidden_channels is not None:
            default = default_hidden_channels(self.width_mult)
            if len(self.hidden_channels) != len(default) or self.hidden_channels[0] != default[0]:
                raise ValueError(
                    f"hidden_channels: {len(default)} widths expected (block 1 first, {default[0]}), got "
                    f"{len(self.hidden_channels)}"
                )
        return self

    @model_validator(mode="after")
    def _kept_bins_fit(self) -> ModelSchema:
        if self.kept_bins is not None:
            if self.bins is None:
                raise ValueError("kept_bins needs a soft-classification model (bins), not regression")
            try:
                OrientationBins(self.bins, tuple(self.kept_bins))
            except ValueError as exc:
                raise ValueError(f"kept_bins: {exc}") from None
        return self


class PreprocessingSchema(_Section):
    """``meta.preprocessing``: every field required. murso-edge always writes them all, and a missing input size
    or normalisation cannot be told from the weights: a default would silently feed the network the wrong tensor."""

    input_width: int = Field(ge=8, le=8192)
    input_height: int = Field(ge=8, le=8192)
    grayscale_to_rgb: bool
    mean: Triple
    std: Annotated[list[Annotated[float, Field(gt=0)]], Field(min_length=3, max_length=3)]
    resize: Literal["area", "pil_bilinear"]


class TrainingSchema(_Section):
    """``meta.training``: how the weights were made, as the trainer (``_training_meta``) and the runner write it.

    :class:`CheckpointMeta` keeps it as the plain mapping (``release`` copies it onto the model card); the schema
    checks its keys and the types readers rely on. ``recipe`` is the training recipe as it was then (its schema may
    have moved on since) and is not re-validated, except ``recipe.data.scene``, from which ``scene_of`` renders the
    synthetic evaluation images."""

    recipe: dict[str, Any] | None = None
    images_seen: Annotated[int, Field(ge=0)] | None = None
    epochs: float | None = Field(None, ge=0)
    wall_s: float | None = Field(None, ge=0)
    device: str | None = None
    threads: PositiveInt | None = None
    torch: str | None = None
    data: str | None = None
    compressed_by: dict[str, Any] | None = None
    distributed: dict[str, Any] | None = None

    @model_validator(mode="after")
    def _scene(self) -> TrainingSchema:
        data = (self.recipe or {}).get("data")
        if data is not None and not isinstance(data, dict):
            raise ValueError("recipe.data: expected a mapping")
        scene = (data or {}).get("scene")
        if scene is not None:
            from murso_edge.data.synthetic import SceneSpec

            try:
                SceneSpec.model_validate(scene)
            except ValidationError as err:
                first = err.errors()[0]
                loc = ".".join(str(p) for p in first["loc"])
                raise ValueError(f"recipe.data.scene.{loc}: {first['msg']}") from None
        return self


class MetaSchema(_Section):
    """A checkpoint's ``meta`` mapping (also the ``murso_edge`` metadata entry of the ONNX artifacts)."""

    model: ModelSchema
    preprocessing: PreprocessingSchema
    training: TrainingSchema = TrainingSchema()


def _schema_error(err: ValidationError) -> str:
    """One error as one line (``field 'meta.preprocesing': unknown key (did you mean 'preprocessing'?)``): an unknown
    key first, since a misspelt section also makes the real one missing and the typo is what to fix."""
    errors = err.errors()
    first = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
    loc = tuple(str(p) for p in first["loc"])
    where = f"field 'meta.{'.'.join(loc)}'" if loc else "'meta'"
    kind, got = first["type"], first.get("input")
    if kind == "extra_forbidden":
        known = _known_keys(loc[:-1])
        near = difflib.get_close_matches(loc[-1], known, n=1)
        what = "unknown key" + (f" (did you mean '{near[0]}'?)" if near else f" (known: {', '.join(known)})")
    elif kind == "missing":
        what = "required field missing"
    elif kind == "model_type":
        what = f"expected a mapping, got {type(got).__name__}"
    else:
        msg = first["msg"].removeprefix("Value error, ")
        what = msg if isinstance(got, dict) else f"{msg}, got {got!r}"
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{where}: {what}{more}"


def _known_keys(loc: tuple[str, ...]) -> list[str]:
    """The keys the schema allows at ``loc``, a path of section names below ``meta``."""
    schema: type[BaseModel] = MetaSchema
    for part in loc:
        ann = schema.model_fields[part].annotation if part in schema.model_fields else None
        if not (isinstance(ann, type) and issubclass(ann, BaseModel)):
            return []
        schema = ann
    return list(schema.model_fields)


def atomic_torch_save(obj: Any, path: Path | str) -> None:
    """Write to a temporary file in the same folder, then rename: a reader never sees half a checkpoint."""
    with atomic_write(path, "wb") as f:
        torch.save(obj, f)


def checkpoint_dict(model: MobileURSONet, meta: CheckpointMeta) -> dict[str, Any]:
    """The saved structure: only tensors, numbers, strings, lists and dicts (loadable with weights_only=True)."""
    meta.model = model.config
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    version = FORMAT_VERSION if meta.model.hidden_channels is None else FORMAT_VERSION_HIDDEN
    return {"format": FORMAT, "format_version": version, "meta": meta.to_dict(), "state_dict": state}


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
    hidden = _infer_hidden(state)
    k = int(w.shape[0])
    if k == 4:
        return ModelConfig(bins=None, num_features=num_features, ori_rank=rank, hidden_channels=hidden)
    n = round(k ** (1 / 3))
    if n**3 != k:
        raise UserError(
            f"{path}: orientation head has {k} outputs, which is neither 4 nor bins^3 (a pruned head's kept bins "
            "are only known from a murso-edge checkpoint)"
        )
    return ModelConfig(bins=n, num_features=num_features, ori_rank=rank, hidden_channels=hidden)


def _infer_hidden(state: dict[str, torch.Tensor]) -> tuple[int, ...] | None:
    """Expansion widths from the expand convs' shapes (blocks 2..17), None where they are MobileNet-v2's own."""
    default = default_hidden_channels()
    widths = [default[0]]
    for block in range(2, len(default) + 1):
        w = state.get(f"features.{block}.conv.0.0.weight")
        widths.append(int(w.shape[0]) if w is not None and w.ndim == 4 else default[block - 1])
    return None if tuple(widths) == default else tuple(widths)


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
        unknown = sorted(str(k) for k in obj if k not in TOP_LEVEL_KEYS)
        if unknown:
            near = difflib.get_close_matches(unknown[0], TOP_LEVEL_KEYS, n=1)
            hint = f"did you mean '{near[0]}'?" if near else f"known: {', '.join(TOP_LEVEL_KEYS)}"
            raise UserError(f"{path}: field '{unknown[0]}': unknown key ({hint})")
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
