"""Named scene presets: ``v1`` (the look every earlier model and figure used), ``broad`` (for new training) and the
``shift-*`` evaluation scenes, each a YAML file under ``data/scenes/``.

A preset file is flat: :class:`~murso_edge.data.synthetic.SceneSpec` fields, plus ``description``, an optional
``seed`` (the split seed of a shift set, so it never overlaps a training stream) and an optional ``base`` (the
name of a preset whose fields this one starts from). ``--scene`` and a recipe's ``scene:`` take either a preset
name or the path of such a file; a misspelt field or a wrong type is one line naming the file and the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from murso_edge.errors import UserError

PRESET_DIR = Path(__file__).with_name("scenes")
_META = ("description", "seed", "base")


class _PresetMeta(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True)

    description: str = ""
    seed: int | None = None
    base: str | None = None


@dataclass(frozen=True)
class ScenePreset:
    """A resolved preset: its name, what it is for, its split seed (if any) and the scene."""

    name: str
    description: str
    seed: int | None
    scene: Any  # SceneSpec (typed loosely: synthetic imports this module lazily)
    path: Path | None


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _is_file_arg(arg: str) -> bool:
    return arg.endswith((".yaml", ".yml")) or "/" in arg or Path(arg).is_file()


def _raw(arg: str, chain: tuple[str, ...] = (), what: str = "--scene") -> tuple[dict[str, Any], _PresetMeta, Path]:
    """The merged field mapping of a preset name or file (its ``base`` chain resolved), its meta, its path."""
    from murso_edge.config import _format_validation, read_yaml

    if _is_file_arg(arg):
        path = Path(arg)
    else:
        path = PRESET_DIR / f"{arg}.yaml"
        if not path.is_file():
            names = ", ".join(preset_names())
            raise UserError(f"{what} {arg!r}: unknown scene preset (expected one of {names}, or a YAML file)")
    data = read_yaml(path)
    try:
        meta = _PresetMeta.model_validate({k: data[k] for k in _META if k in data})
    except ValidationError as err:
        raise UserError(_format_validation(path, err)) from None
    fields = {k: v for k, v in data.items() if k not in _META}
    if meta.base:
        if meta.base in chain:
            raise UserError(f"{path}: field 'base': {meta.base!r} refers back to itself")
        base_fields, _, _ = _raw(meta.base, (*chain, arg), f"{path}: field 'base':")
        fields = {**base_fields, **fields}
    return fields, meta, path


def load_scene(arg: str | Path, what: str = "--scene", base_dir: Path | None = None) -> ScenePreset:
    """Resolve ``--scene NAME|FILE`` to a :class:`ScenePreset`, or raise a one-line :class:`UserError`.

    ``what`` names the option or field in the error; a relative file path is taken from ``base_dir`` if given
    (a recipe's own folder, as for its other paths).
    """
    from murso_edge.config import _format_validation
    from murso_edge.data.synthetic import SceneSpec

    arg = str(arg)
    if base_dir is not None and _is_file_arg(arg) and not Path(arg).is_absolute():
        arg = str(Path(base_dir) / arg)
    fields, meta, path = _raw(arg, (), what)
    try:
        scene = SceneSpec.model_validate(fields)
    except ValidationError as err:
        raise UserError(_format_validation(path, err)) from None
    name = path.stem if not _is_file_arg(arg) else str(path)
    return ScenePreset(name, meta.description, meta.seed, scene, path)


def preset_fields(name: str, base_dir: Path | None = None) -> dict[str, Any]:
    """The fields of a preset, for ``scene: NAME`` inside a recipe (errors become the recipe's field error)."""
    if not isinstance(name, str):
        raise ValueError(f"preset: expected a scene preset name, got {type(name).__name__}")
    try:
        return load_scene(name, "scene", base_dir).scene.model_dump()
    except UserError as err:
        raise ValueError(str(err)) from None
