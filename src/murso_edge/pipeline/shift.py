"""Shifted evaluation sets (``eval.shift`` of a recipe): what a set is, where its definitions come from, and the
checks that must pass before any stage runs.

A model judged only on the renderer that trained it says nothing of images unlike the training set (issue 25:
the shipped 8-bin model scores ESA 0.28 in-domain and 1-2.3 on the shift presets). So a recipe names held-out sets
that differ from training in one way each, and the runner scores the baseline and every candidate on each of
them, in the runtime that runs the artifact, beside the in-domain figures (``pipeline/shift_eval.py``,
``pipeline/report_shift.py``).

A set is one of

- a synthetic scene preset (``data/scenes/``) or scene YAML file, rendered with its own seed:
  ``{name: shift-dark, scene: shift-dark, n: 500}`` (``seed`` defaults to the preset's, else the test split's);
- a SPEED folder and split: ``{name: speed-train, speed: /data/speed, split: train}``;
- a SPEED+ folder and split: ``{name: lightbox, speed_plus: /data/speedplus, split: lightbox/test}``
  (``n``: the first n images; default all);
- ``{include: eval-sets/shift-synthetic.yaml, n: 200}``: the sets an eval-set file lists (``sets:``), with ``n``,
  when given, replacing each set's ``n`` (a quick run: ``--set eval.shift.0.n=50``). ``shift: FILE`` is short for
  ``shift: [{include: FILE}]``.

Relative paths are taken from the current working directory, as a recipe's other paths. Set names become keys of
``report.json`` and columns of ``report.md``: letters, digits, ``-`` and ``_``, unique in a run.

Bad input is one line naming the file and the field (exit 2), found here before the model runs: the schema
catches a malformed entry when the recipe loads (:class:`ShiftEntry`); :func:`resolve_shift_sets` reads the
included files and scene presets, and refuses duplicate names and seeds that render training images;
:func:`open_shift_sets` opens the SPEED folders (labels present and valid, the split there, at least one image).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError, field_validator, model_validator

from murso_edge.errors import UserError

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
DEFAULT_SCENE_IMAGES = 500
SOURCES = ("scene", "speed", "speed_plus", "include")


class ShiftEntry(BaseModel):
    """One entry of ``eval.shift`` (or of an eval-set file's ``sets``): a set, or an include of an eval-set file.

    One class with optional fields rather than a union of classes, so that an error names the field the user
    wrote (``eval.shift.1.split``), not a union member."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str | None = None
    scene: str | None = None  # a preset name (data/scenes/) or a scene YAML file
    speed: str | None = None  # a SPEED (2019) root folder
    speed_plus: str | None = None  # a SPEED+ (2021) root folder
    include: str | None = None  # an eval-set file (``sets:``)
    split: str | None = None  # SPEED: train / test / real / real_test; SPEED+: lightbox/test, sunlamp/test, ...
    n: int | None = None  # scene: images (default 500); SPEED: the first n (default all); include: every set's n
    seed: int | None = None  # scene: render this seed instead of the preset's

    @field_validator("n")
    @classmethod
    def _some_images(cls, v: int | None) -> int | None:
        if v is not None and v < 1:
            raise ValueError(f"a shift set of {v} images scores nothing; give n >= 1 (or leave it out)")
        return v

    @field_validator("seed")
    @classmethod
    def _seed_non_negative(cls, v: int | None) -> int | None:
        if v is not None and v < 0:
            raise ValueError(f"seed {v}: expected a non-negative seed")
        return v

    @field_validator("name")
    @classmethod
    def _plain_name(cls, v: str | None) -> str | None:
        if v is not None and not NAME_RE.match(v):
            raise ValueError(
                "a shift set's name is a key of report.json and a column of report.md: letters, digits, '-' and "
                "'_', starting with a letter or digit, at most 64 characters"
            )
        return v

    @model_validator(mode="after")
    def _one_source(self) -> ShiftEntry:
        given = [k for k in SOURCES if getattr(self, k) is not None]
        if len(given) != 1:
            what = f"it sets {' and '.join(given)}" if given else "it sets none"
            raise ValueError(f"a shift set takes exactly one of {', '.join(SOURCES)} ({what})")
        src = given[0]
        if src == "include":
            extra = [k for k in ("name", "split", "seed") if getattr(self, k) is not None]
            if extra:
                raise ValueError(f"an include takes only 'include' and 'n' (the file names its sets), not {extra[0]!r}")
            return self
        if self.name is None:
            raise ValueError("a shift set needs a 'name' (its key in report.json)")
        if src == "scene":
            if self.split is not None:
                raise ValueError("'split' is for SPEED folders; a scene set renders its own images (seed, n)")
            return self
        if self.seed is not None:
            raise ValueError("'seed' is for scene sets; a SPEED folder's images are fixed")
        from murso_edge.data.speed import SPEED_SPLITS, SPEEDPLUS_SPLITS

        splits = SPEED_SPLITS if src == "speed" else SPEEDPLUS_SPLITS
        if self.split is None:
            raise ValueError(f"a {src} set needs a 'split' (one of {', '.join(splits)})")
        if self.split not in splits:
            raise ValueError(f"split {self.split!r}: not a {src} split (expected one of {', '.join(splits)})")
        return self


def _file_shorthand(v: Any) -> Any:
    """``shift: FILE`` stands for ``shift: [{include: FILE}]``."""
    return [{"include": v}] if isinstance(v, str) else v


# the type of ``EvalData.shift`` (pipeline/recipe.py)
ShiftList = Annotated[list[ShiftEntry] | None, BeforeValidator(_file_shorthand)]


class EvalSetFile(BaseModel):
    """An eval-set file (``eval-sets/*.yaml``): a description and the sets it lists (no includes)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    description: str = ""
    sets: list[ShiftEntry]

    @model_validator(mode="after")
    def _no_nesting(self) -> EvalSetFile:
        if not self.sets:
            raise ValueError("field 'sets': an eval-set file lists at least one set")
        for i, s in enumerate(self.sets):
            if s.include is not None:
                raise ValueError(f"field 'sets.{i}.include': an eval-set file lists sets; it does not include files")
        return self


@dataclass(frozen=True)
class ShiftSet:
    """A resolved shift set: ``kind`` is ``scene``, ``speed`` or ``speed_plus``; ``where`` names the file and field
    that define it (for the errors of :func:`open_shift_sets` and for the report)."""

    name: str
    kind: str
    where: str
    n: int | None
    description: str = ""
    scene: Any = None  # SceneSpec of a scene set
    scene_name: str | None = None
    seed: int | None = None
    root: str | None = None
    split: str | None = None

    def record(self) -> dict[str, Any]:
        """What report.json says of the set's source (``shift.<NAME>.source``)."""
        if self.kind == "scene":
            return {"kind": "scene", "scene": self.scene_name, "seed": self.seed, "n": self.n}
        return {"kind": self.kind, "root": self.root, "split": self.split, "n": self.n}


def _field(where: str, field: str) -> str:
    """``recipes/int8.yaml: field 'eval.shift.0'`` + ``scene`` -> ``... field 'eval.shift.0.scene'``."""
    return where[:-1] + f".{field}'"


def _read_eval_set_file(path: str, where: str) -> EvalSetFile:
    from murso_edge.config import _format_validation, read_yaml

    if not Path(path).is_file():
        raise UserError(f"{where}: {path}: eval-set file not found")
    data = read_yaml(path)
    try:
        return EvalSetFile.model_validate(data)
    except ValidationError as err:
        raise UserError(_format_validation(path, err)) from None


def held_out_seeds(recipe: Any) -> dict[int, str]:
    """Seeds whose poses a shift set must not render: the training stream, calibration, fine-tuning images (the
    pose is drawn first from the seed, so another scene with the same seed shows the same poses)."""
    from murso_edge.data.synthetic import SPLIT_SEEDS

    taken = {SPLIT_SEEDS["train"]: "the reference training stream", SPLIT_SEEDS["calib"]: "calibration"}
    cal = getattr(recipe, "calibration", None)
    cal_seed = _calibration_seed(cal) if cal else None
    if cal_seed is not None:  # a calibration file may render another seed than the calib split's
        taken.setdefault(cal_seed, f"the calibration images ({cal})")
    for i, s in enumerate(getattr(recipe, "stages", [])):
        data = getattr(s, "data", None)
        if data is not None and hasattr(data, "train_seed"):
            taken.setdefault(data.train_seed, f"stage {i}'s fine-tuning images")
    return taken


def _calibration_seed(path: str) -> int | None:
    """The seed a synthetic calibration file renders (its ``seed``, else its split's); None for a SPEED list or a
    file that does not load (the runner reports that one, naming the file)."""
    from murso_edge.compress.calibration import CalibrationSet
    from murso_edge.config import load_config
    from murso_edge.data.synthetic import SPLIT_SEEDS

    try:
        cs = load_config(CalibrationSet, path)
    except UserError:
        return None
    if cs.kind != "synthetic":
        return None
    return cs.seed if cs.seed is not None else SPLIT_SEEDS.get(cs.split)


def resolve_shift_sets(recipe: Any, recipe_path: Path | str | None = None) -> list[ShiftSet]:
    """The recipe's shift sets, includes expanded and scene presets loaded, in order; a one-line :class:`UserError`
    naming the file and field for an unreadable include, an unknown preset, a duplicate name or a seed that renders
    training or calibration images. Reads only small files: run it before the model is loaded."""
    from murso_edge.data.scenes import load_scene
    from murso_edge.data.synthetic import SPLIT_SEEDS

    entries: list[ShiftEntry] = list(recipe.eval.shift or [])
    src = str(recipe_path) if recipe_path is not None else "recipe"
    flat: list[tuple[ShiftEntry, str, int | None]] = []  # (set entry, where, n override)
    for i, e in enumerate(entries):
        where = f"{src}: field 'eval.shift.{i}'"
        if e.include is None:
            flat.append((e, where, None))
            continue
        doc = _read_eval_set_file(e.include, _field(where, "include"))
        flat += [(s, f"{e.include}: field 'sets.{j}'", e.n) for j, s in enumerate(doc.sets)]
    seen: dict[str, str] = {}
    taken = held_out_seeds(recipe)
    out: list[ShiftSet] = []
    for e, where, n_over in flat:
        assert e.name is not None  # the schema requires it outside includes
        if e.name in seen:
            raise UserError(
                f"{_field(where, 'name')}: {e.name!r} already names the set of {seen[e.name]}; shift set names "
                "must be unique (they are keys of report.json)"
            )
        seen[e.name] = where.replace(": field", ", field", 1)
        n = n_over if n_over is not None else e.n
        if e.scene is not None:
            preset = load_scene(e.scene, f"{_field(where, 'scene')}:")
            seed = e.seed if e.seed is not None else preset.seed
            seed = SPLIT_SEEDS["test"] if seed is None else seed
            if seed in taken:
                field = "seed" if e.seed is not None else "scene"
                raise UserError(
                    f"{_field(where, field)}: seed {seed} renders the poses of {taken[seed]}: shift images must be "
                    "held out (give another seed)"
                )
            n = n or DEFAULT_SCENE_IMAGES
            out.append(ShiftSet(e.name, "scene", where, n, preset.description, preset.scene, preset.name, seed))
        else:
            kind = "speed" if e.speed is not None else "speed_plus"
            root = e.speed if e.speed is not None else e.speed_plus
            label = f"{'SPEED+' if kind == 'speed_plus' else 'SPEED'} {e.split}"
            out.append(ShiftSet(e.name, kind, where, n, label, root=root, split=e.split))
    return out


def shift_input_paths(sets: list[ShiftSet], recipe: Any) -> list[Path]:
    """Files and folders the shift sets read (an output may not lie in any of them): includes, SPEED roots, scene
    files given by path."""
    from murso_edge.data.scenes import _is_file_arg

    paths = [Path(e.include) for e in recipe.eval.shift or [] if e.include is not None]
    paths += [Path(s.root) for s in sets if s.root is not None]
    paths += [Path(s.scene_name) for s in sets if s.kind == "scene" and s.scene_name and _is_file_arg(s.scene_name)]
    return paths


def open_shift_sets(sets: list[ShiftSet], meta: Any) -> list[tuple[ShiftSet, Any]]:
    """Each set's ``PoseDataset``: scene sets render at the model's input size (as the in-domain synthetic split);
    a SPEED folder is opened and every label validated (``data/speed.py``). Refused, naming the set's file and
    field: a missing folder, a folder of the other layout, a split whose label file is absent, labels without poses
    (SPEED's test splits), and a set of 0 images."""
    from murso_edge.data.geometry import Camera
    from murso_edge.data.speed import SpeedDataset, Subset, is_speedplus
    from murso_edge.data.synthetic import SyntheticDataset

    out = []
    for s in sets:
        if s.kind == "scene":
            cam = Camera.speed().resized(meta.preprocessing.input_width, meta.preprocessing.input_height)
            out.append((s, SyntheticDataset(s.seed, s.n, cam, s.scene)))
            continue
        here, root = _field(s.where, s.kind), Path(s.root or "")
        if not root.is_dir():
            raise UserError(f"{here}: {root}: dataset folder not found")
        plus = is_speedplus(root)
        if plus != (s.kind == "speed_plus"):
            found = "a SPEED+ folder (it has camera.json)" if plus else "not a SPEED+ folder (no camera.json)"
            raise UserError(f"{here}: {root} is {found}; name it with '{'speed_plus' if plus else 'speed'}:'")
        try:
            ds = SpeedDataset(root, s.split or "")
        except UserError as exc:
            raise UserError(f"{_field(s.where, 'split')}: {exc}") from None
        if not ds.labelled:
            raise UserError(
                f"{_field(s.where, 'split')}: {ds.labels_path} has no pose labels (file names only): a shift set is "
                "scored, so it must be labelled"
            )
        if s.n is not None and s.n < len(ds):
            import numpy as np

            ds = Subset(ds, np.arange(s.n))
        if len(ds) == 0:
            raise UserError(f"{_field(s.where, 'split')}: {ds.labels_path}: a shift set of 0 images")
        out.append((s, ds))
    return out
