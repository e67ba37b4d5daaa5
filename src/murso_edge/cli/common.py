"""CLI plumbing shared by the commands: user errors become one line on stderr and exit code 2."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import typer

from murso_edge.errors import UserError
from murso_edge.io import atomic_write

F = TypeVar("F", bound=Callable[..., Any])
EXIT_USER_ERROR = 2


def fail(message: str, code: int = EXIT_USER_ERROR) -> None:
    typer.echo(f"murso-edge: error: {message}", err=True)
    raise typer.Exit(code)


def user_errors(fn: F) -> F:
    """Decorator: a :class:`UserError` raised inside a command exits 2 with its one-line message."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except UserError as exc:
            fail(str(exc))
        except KeyboardInterrupt:
            typer.echo("murso-edge: interrupted", err=True)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def write_json_atomic(path: Path | str, obj: Any) -> None:
    with atomic_write(path) as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.write("\n")
