"""CLI plumbing shared by the commands: one error path for every expected failure.

Every command is wrapped in :func:`user_errors`, which

- turns a :class:`UserError` into ``murso-edge: error: MESSAGE`` on stderr and exit code 2;
- does the same for an OS error on a user's path (permission, read-only file system, disk full, a folder where a
  file was expected, ...), naming the path;
- handles SIGTERM (a CI cancel, ``timeout``) like Ctrl-C: both unwind the stack, so every staging folder and temp
  file is cleaned up by its context manager, and the command ends with ``murso-edge: interrupted`` and exit 130
  (143 for SIGTERM);
- opens an :func:`murso_edge.io.input_scope` in which the command's input options (``--model``, ``--recipe``,
  ``--data``, ``--target``, ...) and the running program are noted as inputs and its output options (``--out``,
  ``--json``, ``--submission``, ``--card-md``, ``--curve``, ``--out-dir``) are claimed as outputs, before the
  command runs: an output that would replace an input (under any name: a link, ``..``, a hard link) or another
  output of the same command is refused at once, and every later file write checks the same (``murso_edge.io``).

Unexpected exceptions keep their traceback: they are bugs, and the traceback is the bug report.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import inspect
import json
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import typer

from murso_edge.errors import Terminated, UserError
from murso_edge.io import atomic_write, claim_output, input_scope, note_input

F = TypeVar("F", bound=Callable[..., Any])
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

# OS errors that describe the user's environment or paths, not a bug in murso-edge
USER_ERRNOS = frozenset(
    {
        errno.EACCES,
        errno.EPERM,
        errno.ENOENT,
        errno.ENOTDIR,
        errno.EISDIR,
        errno.EEXIST,
        errno.ENOTEMPTY,
        errno.ENOSPC,
        errno.EDQUOT,
        errno.EROFS,
        errno.EFBIG,
        errno.ENAMETOOLONG,
        errno.ELOOP,
        errno.EXDEV,
        errno.EIO,
        errno.EMFILE,
        errno.ENFILE,
        errno.EBUSY,
        errno.ETXTBSY,
    }
)
# options that name files or folders a command reads (``submission`` is an input of ``score`` only)
INPUT_OPTIONS = frozenset(
    {
        "model",
        "recipe",
        "checkpoint",
        "data",
        "labels",
        "reference",
        "report",
        "budget",
        "scene_from",
        "resume_from",
        "target",
        "targets",
        "sign_key",
    }
)
INPUT_OPTIONS_BY_COMMAND = {"score": frozenset({"submission"}), "synth": frozenset({"scene_file"})}
# options that name outputs, with the flag that names them in messages; some commands' outputs are folders
OUTPUT_OPTIONS = {
    "out": "--out",
    "json_out": "--json",
    "submission": "--submission",
    "card_md": "--card-md",
    "curve": "--curve",
    "out_dir": "--out-dir",
}
NOT_OUTPUTS_BY_COMMAND = {"score": frozenset({"submission"})}
FOLDER_OUTPUTS = frozenset({("synth", "out"), ("gate", "out_dir"), ("export", "out")})


def fail(message: str, code: int = EXIT_USER_ERROR) -> None:
    typer.echo(f"murso-edge: error: {message}", err=True)
    raise typer.Exit(code)


def os_error_message(exc: OSError) -> str:
    """One line for an OS error: the path(s) it concerns, then what the system said."""
    what = exc.strerror or errno.errorcode.get(exc.errno or 0, "") or str(exc)
    if exc.filename is not None and exc.filename2 is not None:
        return f"{exc.filename} -> {exc.filename2}: {what}"
    if exc.filename is not None:
        return f"{exc.filename}: {what}"
    return what


def is_user_os_error(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in USER_ERRNOS


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While active, SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: Any) -> None:
        raise Terminated(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _running_program() -> list[Path]:
    """The script being run and the murso_edge package: an output must never replace the code that writes it."""
    import murso_edge

    found = [Path(murso_edge.__file__).parent]
    if sys.argv and sys.argv[0] and os.path.isfile(sys.argv[0]):
        found.append(Path(sys.argv[0]))
    return found


def _note_inputs(fn: Callable[..., Any], args: tuple, kwargs: dict[str, Any]) -> None:
    """Note the command's input options and claim its output options (inputs first, so claims check them)."""
    note_input(*_running_program())
    try:
        bound = inspect.signature(fn).bind_partial(*args, **kwargs)
    except TypeError:
        return
    command = fn.__name__
    names = INPUT_OPTIONS | INPUT_OPTIONS_BY_COMMAND.get(command, frozenset())
    for name, value in bound.arguments.items():
        if name in names and isinstance(value, (str, Path)):
            note_input(value)
        elif name in names and isinstance(value, (list, tuple)):
            note_input(*(v for v in value if isinstance(v, (str, Path))))
    outputs = {k: v for k, v in OUTPUT_OPTIONS.items() if k not in NOT_OUTPUTS_BY_COMMAND.get(command, frozenset())}
    for name, value in bound.arguments.items():
        if name in outputs and isinstance(value, (str, Path)):
            claim_output(value, outputs[name], folder=(command, name) in FOLDER_OUTPUTS)


def user_errors(fn: F) -> F:
    """Decorator: expected failures exit 2 with one line; interrupts 130 (SIGTERM 143); bugs keep tracebacks."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with input_scope(), sigterm_as_interrupt():
                _note_inputs(fn, args, kwargs)
                return fn(*args, **kwargs)
        except UserError as exc:
            fail(str(exc))
        except Terminated:
            typer.echo("murso-edge: interrupted (SIGTERM)", err=True)
            raise typer.Exit(EXIT_TERMINATED) from None
        except KeyboardInterrupt:
            typer.echo("murso-edge: interrupted", err=True)
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except OSError as exc:
            if not is_user_os_error(exc):
                raise
            fail(os_error_message(exc))

    return wrapper  # type: ignore[return-value]


def write_json_atomic(path: Path | str, obj: Any) -> None:
    """A JSON output (``--json``): never over one of the command's inputs, never half written."""
    claim_output(path)
    with atomic_write(path) as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.write("\n")


def parse_wxh(value: str, option: str, example: str = "1920x1200") -> tuple[int, int]:
    """``--size 64x40`` -> (64, 40): width and height of an image size option; a user error naming the option
    otherwise. Ranges are the caller's (each command knows what sizes it can render or run)."""
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise UserError(f"{option} {value!r}: expected WIDTHxHEIGHT, e.g. {example}") from None
    return w, h
