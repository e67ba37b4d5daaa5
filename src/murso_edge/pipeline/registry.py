"""The table of stage kinds a recipe may name: each stage registers itself in one line,
``register_stage(MySettings, run_my_stage)``, next to its settings class (its ``kind`` field is the key).

The recipe's ``stages:`` list is a pydantic discriminated union built from this table, so an unknown ``kind`` or an
unknown field of a known kind fails with one line naming the file and the field. A stage registered after the
recipe schema was built (a plug-in, a test's toy stage) rebuilds it: :func:`on_register` listeners are told.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Union

from pydantic import Field

from murso_edge.pipeline.base import StageSettings

StageFn = Callable[..., Any]

# the modules whose import registers the built-in stages (imported on the first look-up, not here: they import
# this module to register themselves)
BUILTIN_MODULES = (
    "murso_edge.compress.stages",
    "murso_edge.train.finetune",
    "murso_edge.prune.stage",
    "murso_edge.qat.stage",
    "murso_edge.mixed.stage",  # issue 26: mixed_precision
)


@dataclass(frozen=True)
class StageSpec:
    """A registered stage: its settings class (what the recipe entry parses into, and where the stage's
    declarations live) and the function that runs it, ``run(settings, model, ctx) -> StageOutcome``."""

    settings: type[StageSettings]
    run: StageFn

    @property
    def kind(self) -> str:
        return kind_of(self.settings)


_TABLE: dict[str, StageSpec] = {}
_LISTENERS: list[Callable[[], None]] = []
_builtins_loaded = False


def kind_of(settings: type[StageSettings]) -> str:
    field = settings.model_fields.get("kind")
    if field is None or not isinstance(field.default, str):
        raise TypeError(f"{settings.__name__}: a stage's settings need a field kind: Literal['...'] = '...'")
    return field.default


def register_stage(settings: type[StageSettings], run: StageFn) -> StageSpec:
    """Add a stage kind to the table (idempotent for the same class; another class under a taken kind is a bug)."""
    if not (isinstance(settings, type) and issubclass(settings, StageSettings)):
        raise TypeError(f"{settings!r} is not a StageSettings subclass")
    # a plugin's kind is checked against the built-ins, so those load first; a built-in does not load the others
    # (it is itself being imported: ``import murso_edge.qat.stage`` alone would come back to its half-made module
    # through ``mixed.stage``), and ``stages()`` orders the kinds whoever registered first
    if settings.__module__ not in BUILTIN_MODULES:
        _load_builtins()
    spec = StageSpec(settings, run)
    old = _TABLE.get(spec.kind)
    if old is not None and old.settings is not settings:
        raise ValueError(f"stage kind {spec.kind!r} is already registered by {old.settings.__qualname__}")
    _TABLE[spec.kind] = spec
    if old is None:
        for listener in list(_LISTENERS):
            listener()
    return spec


def on_register(listener: Callable[[], None]) -> None:
    """Call ``listener`` whenever a new stage kind is registered (the recipe schema rebuilds its union)."""
    _LISTENERS.append(listener)


def _load_builtins() -> None:
    global _builtins_loaded
    if not _builtins_loaded:
        _builtins_loaded = True
        for module in BUILTIN_MODULES:
            importlib.import_module(module)


def stages() -> dict[str, StageSpec]:
    """Every registered stage, by kind: the built-ins in :data:`BUILTIN_MODULES` order whichever was imported first,
    then the others in registration order (the order an unknown-kind error lists them in)."""
    _load_builtins()
    rank = {m: i for i, m in enumerate(BUILTIN_MODULES)}
    order = sorted(enumerate(_TABLE.values()), key=lambda e: (rank.get(e[1].settings.__module__, len(rank)), e[0]))
    return {spec.kind: spec for _, spec in order}


def stage_union() -> Any:
    """The discriminated union of every registered stage's settings: what a ``stages:`` entry parses into."""
    classes = tuple(s.settings for s in stages().values())
    return Annotated[Union[classes], Field(discriminator="kind")]  # noqa: UP007


def stage_function(kind: str) -> StageFn:
    return stages()[kind].run
