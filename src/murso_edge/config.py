"""Loading YAML recipes into typed (pydantic) configs, with one-line errors naming the file and the field.

A recipe is user input: an unknown key, a wrong type or a missing file must say which file, which field path and
what was expected, so that a CI log line is enough to fix it. The shared YAML reader (:func:`read_yaml`)
also bounds how deeply a document may nest (:data:`MAX_NESTING`, :func:`check_nesting`): a hostile ``[[[[...]]]]`` would
otherwise end in a ``RecursionError`` traceback in the parser or in whatever walks the result next.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from murso_edge.errors import UserError

T = TypeVar("T", bound=BaseModel)
MAX_NESTING = 64  # levels of mappings/lists; murso-edge's own files use fewer than 10


def check_nesting(data: Any, source: Path | str, limit: int = MAX_NESTING) -> None:
    """Refuse a document nested deeper than ``limit`` levels (or referring to itself through a YAML alias).

    Iterative, so that the check itself cannot overflow the stack; a node shared through aliases is walked once
    per depth it is reached at, so an alias bomb is cheap too.
    """
    deepest: dict[int, int] = {}
    stack: list[tuple[Any, int]] = [(data, 1)]
    while stack:
        node, depth = stack.pop()
        if not isinstance(node, (dict, list, tuple)):
            continue
        if depth > limit:
            raise UserError(f"{source}: nested deeper than {limit} levels (or refers to itself); refusing to read it")
        if deepest.get(id(node), 0) >= depth:
            continue
        deepest[id(node)] = depth
        stack.extend((child, depth + 1) for child in (node.values() if isinstance(node, dict) else node))


def _format_validation(path: Path | str, err: ValidationError) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "<root>"
    kind = first["type"]
    if kind == "extra_forbidden":
        what = "unknown key"
    elif kind == "missing":
        what = "required field missing"
    else:
        msg = first["msg"].removeprefix("Value error, ")
        got = first.get("input")
        # a section's own check names its fields itself; echoing the whole section back would bury the message
        what = msg if isinstance(got, dict | list) else f"{msg} (got {got!r})"
    more = f" (+{len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    if not first["loc"]:
        return f"{path}: {what}{more}"
    return f"{path}: field '{loc}': {what}{more}"


def read_yaml(path: Path | str) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: file not found")
    from murso_edge.io import note_input

    note_input(p)
    try:
        data = yaml.safe_load(p.read_text())
    except UnicodeDecodeError:
        raise UserError(f"{p}: not a text (UTF-8) YAML file") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise UserError(f"{p}: not valid YAML{where}") from None
    except RecursionError:  # the composer recurses once per level
        raise UserError(f"{p}: nested deeper than {MAX_NESTING} levels; refusing to read it") from None
    check_nesting(data, p)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise UserError(f"{p}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def _child(node: Any, part: str, key: str, source: str, create: bool) -> Any:
    """One step of a ``--set`` path: a mapping key, or a list index (``stages.1.name``)."""
    if isinstance(node, list):
        if not part.isdigit() or int(part) >= len(node):
            raise UserError(f"{source}: field '{key}': {part!r} is not an index of a {len(node)}-item list")
        return node[int(part)]
    if not isinstance(node, dict):
        raise UserError(f"{source}: field '{key}': cannot set inside a non-mapping value")
    child = node.get(part)
    if child is None and create:
        child = node[part] = {}
    return child


def apply_overrides(data: dict[str, Any], overrides: list[str], source: str) -> dict[str, Any]:
    """Apply ``a.b.c=value`` overrides (value parsed as YAML) to a nested dict, in place; list items by index."""
    for item in overrides:
        if "=" not in item:
            raise UserError(f"--set {item!r}: expected FIELD.PATH=VALUE")
        key, raw = item.split("=", 1)
        parts = [k for k in key.strip().split(".") if k]
        if not parts:
            raise UserError(f"--set {item!r}: empty field path")
        try:
            value = yaml.safe_load(raw)
        except (yaml.YAMLError, RecursionError):
            raise UserError(f"--set {item!r}: the value is not valid YAML") from None
        check_nesting(value, f"--set {key}")
        node: Any = data
        for part in parts[:-1]:
            node = _child(node, part, key, source, create=True)
        last = parts[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise UserError(f"{source}: field '{key}': {last!r} is not an index of a {len(node)}-item list")
            node[int(last)] = value
        elif isinstance(node, dict):
            node[last] = value
        else:
            raise UserError(f"{source}: field '{key}': cannot set inside a non-mapping value")
    return data


def load_config(model: type[T], path: Path | str, overrides: list[str] | None = None) -> T:
    """Parse the YAML file at ``path`` (plus ``--set`` overrides) into ``model``, or raise :class:`UserError`."""
    data = apply_overrides(read_yaml(path), overrides or [], str(path))
    try:
        cfg = model.model_validate(data, context={"base_dir": Path(path).resolve().parent})
    except ValidationError as err:
        raise UserError(_format_validation(path, err)) from None
    return cfg
