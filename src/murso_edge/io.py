"""Writes that cannot lose data: atomic files, atomically published output folders, and input protection.

``atomic_write(path)``
    writes to ``.NAME.PID-RANDOM.murso-tmp`` beside the target and renames it over the target. A temp file left by
    a killed process (SIGKILL, power loss) is removed by the next write into the same folder once its owner is gone
    (the PID in the name is not running, or is running but started after the file was written: a reused PID).

``staged_dir(out, inputs)``
    yields an empty staging folder; when the block succeeds it becomes ``out`` with **one** atomic operation. ``out``
    is a real folder (``cp -r``, ``rsync -a`` and ``tar`` copy it as one); the hidden sibling ``.NAME.murso-edge/``
    holds the lock, the staging folder and the listing of the published folder (``out-<dev>-<inode>.json``: named by
    the folder's inode, which the publishing rename keeps, so the listing always describes whichever folder is at
    ``out``). Publishing is a rename where ``out`` does not exist, else one ``renameat2(RENAME_EXCHANGE)`` of the
    stage and the previous output, so a SIGKILL at any instant leaves either the complete previous output or the
    complete new one, never neither. Where the kernel or file system has no exchange, it is two renames with a
    journal (``publishing.json``) that the next run completes before anything else. The lock (``fcntl.flock``: a
    second concurrent writer fails at once with "another murso-edge run is writing OUT"); anything else found in
    the sibling (staging folders, previous outputs, listings of folders gone) is removed by the next run, under it.

    It refuses (``UserError``, one line, exit 2) an ``out`` that is an existing file, a symbolic link it did not
    make, a non-empty folder it did not write, a folder of its own to which someone added files, an output of
    another kind (a bundle over a quantize output), and an ``out`` that is, contains or lies inside one of
    ``inputs`` (or of the paths noted with :func:`note_input` during the command). A plain folder written by an
    older murso-edge (it holds ``report.json``, a bundle ``manifest.json`` or ``gate.json``) and a link-style output
    (murso-edge before issue 23 published a symbolic link to a version folder) are replaced in the same exchange.

Inputs and outputs of one command: inside :func:`input_scope` (the CLI opens one per command), every path the command
reads is noted (:func:`note_input`: the CLI notes the input options, the readers note what they open) and every
output option is claimed (:func:`claim_output`) before the command works. A claim is refused where it names another
output of the same command, or an input under any name (a symbolic link, ``..``, a hard link) or an existing file
inside a noted input folder; ``atomic_write`` and ``staged_dir`` repeat the input check at every write, so no option
and no input noted later can be forgotten. (The board runtime, ``board/runtime.py``, carries its
own copy of the file helper because it must not import the toolkit.)
"""

from __future__ import annotations

import contextlib
import contextvars
import ctypes
import errno
import fcntl
import functools
import json
import os
import re
import secrets
import shutil
import signal
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from murso_edge.errors import UserError

TMP_SUFFIX = ".murso-tmp"
STATE_SUFFIX = ".murso-edge"
OUTPUT_FORMAT = "murso-edge-output"
LEGACY_TMP_MAX_AGE_S = 3600.0  # temp files of the previous naming carry no PID: removed once surely abandoned
_TMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-[0-9a-f]+" + re.escape(TMP_SUFFIX) + r"$")
_VERSION_RE = re.compile(r"^v-\d+-\d+$")
# artifact names an older murso-edge wrote into a plain output folder (quantize, export, gate)
LEGACY_ARTIFACTS = frozenset(
    {
        "report.json",
        "report.md",
        "model_fp32.onnx",
        "model_int8.onnx",
        ".prepared_fp32.onnx",
        "manifest.json",
        "model.onnx",
        "model.qdq.onnx",
        "model.float.onnx",
        "preprocess.json",
        "decoding.json",
        "run.py",
        "gate.json",
        "gate.md",
        "junit.xml",
    }
)
LEGACY_MARKER = ".murso-edge-output"

# --------------------------------------------------------------------------------------------------- inputs


@dataclass
class _Scope:
    """What one command reads and writes: the inputs it noted, the outputs it claimed, inputs it updates."""

    inputs: list[Path] = field(default_factory=list)
    outputs: list[tuple[Path, str, bool]] = field(default_factory=list)  # (path, option, is a folder)
    in_place: list[Path] = field(default_factory=list)


_SCOPE: contextvars.ContextVar[_Scope | None] = contextvars.ContextVar("murso_edge_io_scope", default=None)


@contextlib.contextmanager
def input_scope() -> Iterator[None]:
    """Collect the inputs and outputs of one command (see :func:`note_input`, :func:`claim_output`).

    Outside a scope nothing is recorded and only the checks a caller asks for explicitly apply.
    """
    token = _SCOPE.set(_Scope())
    try:
        yield
    finally:
        _SCOPE.reset(token)


def note_input(*paths: Path | str | None) -> None:
    """Record paths this command reads, so that no output of the same command may replace or contain them."""
    scope = _SCOPE.get()
    if scope is None:
        return
    for p in paths:
        if p is not None and str(p) and os.path.lexists(p):
            scope.inputs.append(Path(p))


def noted_inputs() -> tuple[Path, ...]:
    scope = _SCOPE.get()
    return tuple(scope.inputs) if scope is not None else ()


def updates_in_place(path: Path | str) -> None:
    """Declare that this command replaces ``path`` by design although it reads it (``train --resume``'s
    ``last.pt``): the one exception to "an output never replaces an input", and an explicit one."""
    scope = _SCOPE.get()
    if scope is not None:
        scope.in_place.append(Path(path))


def _forms(p: Path) -> tuple[Path, Path]:
    """The lexical absolute path and the fully resolved one: an overlap through a symlink is an overlap too."""
    return Path(os.path.abspath(p)), Path(os.path.realpath(p))


def _within(child: Path, parent: Path) -> bool:
    return child != parent and parent in child.parents


def _identity(p: Path) -> tuple[int, int] | None:
    for form in (p, _forms(p)[0]):
        try:
            st = os.stat(form)
        except OSError:
            continue
        return st.st_dev, st.st_ino
    return None


def _same(a: Path, b: Path) -> bool:
    """One file under two names: equal after resolving links and ``..``, or one inode (a hard link)."""
    if any(x == y for x, y in zip(_forms(a), _forms(b))):
        return True
    ia = _identity(a)
    return ia is not None and os.path.isfile(_forms(a)[1]) and ia == _identity(b)


def _claimed_as(path: Path) -> str | None:
    scope = _SCOPE.get()
    for p, option, _folder in scope.outputs if scope is not None else ():
        if _same(p, path):
            return option
    return None


def _file_clash(out: Path, inputs: Iterable[Path | str]) -> str | None:
    """How writing the file ``out`` would destroy an input (None when it would not)."""
    scope = _SCOPE.get()
    if scope is not None and any(_same(out, p) for p in scope.in_place):
        return None
    for inp in (*(Path(i) for i in inputs), *noted_inputs()):
        if _forms(out)[0] == _forms(inp)[0]:
            return f"the input {inp}"
        if _forms(out)[1] == _forms(inp)[1]:
            return f"the input {inp} (the same file under another name)"
        if _same(out, inp):
            return f"the input {inp} (a hard link to it)"
        inside = any(_within(o, i) for o, i in zip(_forms(out), _forms(inp)))
        # 'data/new/../train.json' does not exist yet as written, but the write would create 'new' and land on it
        exists = os.path.lexists(out) or os.path.lexists(_forms(out)[0])
        if inside and exists and os.path.isdir(inp):
            return f"a file inside the input folder {inp}"
    return None


def check_not_input(out: Path | str, inputs: Iterable[Path | str] = (), folder: bool = True) -> None:
    """Refuse an output path that is one of ``inputs`` (or a noted input), contains one, or lies inside one.

    A file output (``folder=False``) is refused where it is an input under another name (a symbolic link, a
    ``..`` path, a hard link) or would replace an existing file inside an input folder (a data set's labels); a new
    file may be written next to the data.
    """
    out = Path(out)
    if not folder:
        clash = _file_clash(out, inputs)
        if clash is not None:
            what = _claimed_as(out) or "the output"
            raise UserError(
                f"{out}: {what} would replace {clash}, which this command reads; refusing to write it "
                "(choose another path)"
            )
        return
    for inp in (*(Path(i) for i in inputs), *noted_inputs()):
        for o, i in zip(_forms(out), _forms(inp)):
            if o == i:
                how = "is"
            elif _within(i, o):
                how = "contains"
            elif _within(o, i) and os.path.isdir(i):
                how = "lies inside"
            else:
                continue
            raise UserError(f"{out}: the output {how} the input {inp}; refusing to write there (choose another path)")


def claim_output(path: Path | str, option: str | None = None, folder: bool = False, append: bool = False) -> Path:
    """Declare an output of this command before any work (the CLI does it for every output option).

    Refuses a file output that would replace an input (:func:`check_not_input`), a folder where a file goes, a
    file in a parent's place, two outputs of one command on one path (``release --out m.pt --card-md m.pt``) and
    a file output inside a folder output of the same command. ``option`` names the output in messages
    (``--card-md``); None re-claims a path already claimed (a writer checking the path its caller declared).
    ``append``: a file the command appends to (a CI job summary): only the clashes are checked; whether it can be
    written is the caller's concern. Returns the path.
    """
    path = Path(path)
    scope = _SCOPE.get()
    claims = scope.outputs if scope is not None else []
    if option is None:
        option = next((o for p, o, _f in claims if _same(path, p)), "the output folder" if folder else "the output")
    for other, other_option, other_folder in claims:
        if other_option == option:
            continue
        if _same(path, other):
            raise UserError(
                f"{path}: {option} and {other_option} name the same file; refusing to write one over the other "
                "(give each output its own path)"
            )
        if (folder or other_folder) and any(
            _within(o, i) or _within(i, o) for o, i in zip(_forms(path), _forms(other))
        ):
            raise UserError(f"{path}: {option} and {other_option} ({other}) overlap; give each output its own path")
    if scope is not None and not any(o == option and _same(path, p) for p, o, _f in claims):
        claims.append((path, option, folder))
    if folder or append:
        check_not_input(path, folder=folder)
        return path
    return guard_output_file(path)


def guard_output_file(path: Path | str, inputs: Iterable[Path | str] = ()) -> Path:
    """Check a file output before any work: not an input, not a folder, not inside a file. Returns it as a Path."""
    path = Path(path)
    check_not_input(path, inputs, folder=False)
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give a file name for this output")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{path}: {parent} is a file, not a folder")
            break
    return path


# --------------------------------------------------------------------------------------------------- processes


def _boot_time() -> float | None:
    try:
        for line in Path("/proc/stat").read_text().splitlines():
            if line.startswith("btime "):
                return float(line.split()[1])
    except OSError:
        pass
    return None


def _process_start(pid: int) -> float | None:
    """Start time (epoch seconds) of a running process, from /proc; None where /proc cannot tell."""
    boot = _boot_time()
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[-1].split()
    if boot is None or len(fields) < 20:
        return None
    return boot + int(fields[19]) / os.sysconf("SC_CLK_TCK")


def owner_alive(pid: int, since: float) -> bool:
    """Whether process ``pid`` exists and is the one that made a file at time ``since`` (not a reused PID)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # someone else's live process
    start = _process_start(pid)
    return start is None or start <= since + 2.0


# --------------------------------------------------------------------------------------------------- files


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _tmp_name(target: str) -> str:
    return f".{target}.{os.getpid()}-{secrets.token_hex(4)}{TMP_SUFFIX}"


def sweep_stale_tmp(folder: Path | str) -> list[Path]:
    """Remove temp files of killed writers in ``folder`` (ours by name, owner gone); returns what was removed."""
    folder = Path(folder)
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    now = time.time()
    for e in entries:
        m = _TMP_RE.match(e.name)
        legacy = _LEGACY_TMP_RE.match(e.name)
        try:
            st = e.stat(follow_symlinks=False)
        except OSError:
            continue
        stale = (m is not None and not owner_alive(int(m["pid"]), st.st_mtime)) or (
            legacy is not None and (folder / legacy[1]).exists() and now - st.st_mtime > LEGACY_TMP_MAX_AGE_S
        )
        if stale and e.is_file(follow_symlinks=False):
            with contextlib.suppress(OSError):
                os.unlink(e.path)
                removed.append(Path(e.path))
    return removed


def _reraise_naming(exc: OSError, path: Path) -> None:
    """Re-raise an OS error, naming ``path`` when it named nothing (ENOSPC on write names no file)."""
    if exc.filename is not None or exc.errno is None:
        raise exc
    raise type(exc)(exc.errno, exc.strerror or str(exc), str(path)) from exc


@contextlib.contextmanager
def atomic_write(path: Path | str, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success it replaces ``path``, on any error or signal it is deleted."""
    path = Path(path)
    check_not_input(path, folder=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_tmp(path.parent)
    tmp = path.parent / _tmp_name(path.name)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666 & ~_umask())
    try:
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        _reraise_naming(exc, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------------------------------- folders


def state_dir(out: Path | str) -> Path:
    """The hidden sibling that holds ``out``'s lock, listing and staging."""
    out = Path(out)
    return out.parent / f".{out.name}{STATE_SUFFIX}"


def _meta_path(state: Path, folder: Path) -> Path | None:
    """Where the listing of the folder now at ``folder`` is kept: named by its inode, which a rename keeps."""
    try:
        st = os.stat(folder, follow_symlinks=False)
    except OSError:
        return None
    return state / f"out-{st.st_dev}-{st.st_ino}.json"


def _own_meta(out: Path) -> dict[str, Any] | None:
    """The recorded listing of ``out`` if it is a real folder murso-edge published (else None)."""
    if out.is_symlink() or not out.is_dir():
        return None
    meta_path = _meta_path(state_dir(out), out)
    meta = _read_json(meta_path) if meta_path is not None and meta_path.is_file() else None
    return meta if isinstance(meta, dict) and meta.get("format") == OUTPUT_FORMAT else None


def _link_version(out: Path) -> Path | None:
    """The version folder of a link-style output (murso-edge <= issue 23 published a link to it); else None."""
    if not out.is_symlink():
        return None
    target = os.readlink(out)
    state = state_dir(out)
    parts = Path(target).parts
    if len(parts) != 2 or parts[0] != state.name or not _VERSION_RE.match(parts[1]):
        return None
    version = state / parts[1]
    return version if version.is_dir() else None


def current_version(out: Path | str) -> Path | None:
    """The folder holding ``out``'s current complete content if ``out`` is a murso-edge output; else None.

    That is ``out`` itself for a published folder, or the version folder a link-style output points at.
    """
    out = Path(out)
    if out.is_symlink():
        return _link_version(out)
    return out if _own_meta(out) is not None else None


def _listing(root: Path) -> list[str]:
    """Every path under ``root`` (relative, folders with a trailing '/'), without following links."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        out.extend(f"{(rel / d).as_posix()}/" for d in dirnames)
        out.extend((rel / f).as_posix() for f in filenames)
    return sorted(out)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def kind_of(folder: Path) -> str | None:
    """What a plain folder of murso-edge artifacts is, from its content: quantize, bundle or gate; else None.

    (A data set is never recognised from its content: a SPEED download looks like one. Only the listing recorded
    at publish time makes a folder murso-edge's.)
    """
    if (folder / LEGACY_MARKER).is_file():
        marker = _read_json(folder / LEGACY_MARKER)
        if isinstance(marker, dict) and isinstance(marker.get("kind"), str):
            return marker["kind"]
    report = _read_json(folder / "report.json") if (folder / "report.json").is_file() else None
    if isinstance(report, dict) and (report.get("format") == "murso-edge-report" or {"recipe", "files"} <= set(report)):
        return "quantize"
    manifest = _read_json(folder / "manifest.json") if (folder / "manifest.json").is_file() else None
    if isinstance(manifest, dict) and manifest.get("format") == "murso-edge-bundle":
        return "bundle"
    if (folder / "gate.json").is_file() and isinstance(_read_json(folder / "gate.json"), dict):
        return "gate"
    return None


def _legacy_known(folder: Path) -> set[str]:
    known = set(LEGACY_ARTIFACTS) | {LEGACY_MARKER}
    for name in ("report.json", "manifest.json"):
        doc = _read_json(folder / name) if (folder / name).is_file() else None
        if isinstance(doc, dict) and isinstance(doc.get("files"), dict):
            known |= {str(k) for k in doc["files"]}
    return known


_LEGACY_TMP_RE = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]{8}\.tmp$")


def _is_own_entry(entry: Path) -> bool:
    """Entries that are murso-edge's bookkeeping or a nested output it writes into another (the gate's folder).

    Links and state folders of nested staged outputs, temp files (current and previous naming) and plain folders
    holding only gate results count; a nested bundle or quantize folder does not (a user put it there).
    """
    name = entry.name
    if _TMP_RE.match(name) or (name.startswith(".") and name.endswith(STATE_SUFFIX) and entry.is_dir()):
        return True
    legacy = _LEGACY_TMP_RE.match(name)
    if legacy and legacy["name"] in LEGACY_ARTIFACTS:
        return True
    if entry.is_symlink():
        return _link_version(entry) is not None
    if _own_meta(entry) is not None:
        return True
    if not entry.is_dir() or kind_of(entry) != "gate":
        return False
    return all(p.name in LEGACY_ARTIFACTS or _TMP_RE.match(p.name) for p in entry.iterdir())


def _foreign_entry(folder: Path, known: set[str] | None) -> str | None:
    """The first entry of ``folder`` murso-edge did not write (None when all are its own).

    ``known`` is the recorded listing of an own version (relative paths), or None for a legacy plain folder, where
    top-level artifact names (and the files its report or manifest lists) are accepted.
    """
    if known is None:
        allowed = _legacy_known(folder)
        for entry in sorted(folder.iterdir()):
            if entry.name not in allowed and not _is_own_entry(entry):
                return entry.name
        return None
    # a gate of murso-edge before issue 23 could write its three files into an output (--out-dir out/int8), after
    # which that output could never be replaced: those are murso-edge's own files too
    gate = _read_json(folder / "gate.json") if (folder / "gate.json").is_file() else None
    stray_gate = {"gate.json", "gate.md", "junit.xml"} if isinstance(gate, dict) and "checks" in gate else set()
    for dirpath, dirnames, filenames in os.walk(folder):
        rel = Path(dirpath).relative_to(folder)
        for d in list(dirnames):
            key = f"{(rel / d).as_posix()}/"
            if key not in known:
                if not _is_own_entry(Path(dirpath) / d):
                    return key
                dirnames.remove(d)  # a nested output of murso-edge: its own rules apply when it is replaced
        for f in filenames:
            key = (rel / f).as_posix()
            if key not in known and key not in stray_gate and not _is_own_entry(Path(dirpath) / f):
                return key
    return None


def _version_meta(version: Path) -> dict[str, Any] | None:
    meta = _read_json(version.parent / f"{version.name}.json")
    return meta if isinstance(meta, dict) and meta.get("format") == OUTPUT_FORMAT else None


def _existing_kind(out: Path) -> str | None:
    own = _own_meta(out)
    if own is not None:
        return own.get("kind") or kind_of(out)
    version = _link_version(out)
    if version is not None:
        meta = _version_meta(version) or {}
        return meta.get("kind") or kind_of(version)
    return kind_of(out) if out.is_dir() and not out.is_symlink() else None


def _check_target(out: Path, overwrite: bool) -> None:
    """Refuse what must not be replaced; everything accepted here is murso-edge's own (or empty)."""
    hint = "choose another output or move it away"
    if out.is_symlink():
        version = _link_version(out)
        if version is None:
            raise UserError(f"{out}: is a symbolic link murso-edge did not create; refusing to replace it ({hint})")
        meta = _version_meta(version)
        foreign = None if overwrite else _foreign_entry(version, set(meta["files"]) if meta else None)
        if foreign is not None:
            raise UserError(f"{out}: holds {foreign}, which murso-edge did not write; refusing to replace it ({hint})")
        return
    if not out.exists():
        return
    if not out.is_dir():
        raise UserError(f"{out}: an existing file is where the output folder would go; refusing to replace it ({hint})")
    own = _own_meta(out)
    if own is not None:
        foreign = None if overwrite else _foreign_entry(out, set(own.get("files", [])))
        if foreign is not None:
            raise UserError(f"{out}: holds {foreign}, which murso-edge did not write; refusing to replace it ({hint})")
        return
    entries = list(out.iterdir())
    if not entries or overwrite:
        return
    if kind_of(out) is None:
        raise UserError(
            f"{out}: folder holds files murso-edge did not write (e.g. {sorted(e.name for e in entries)[0]}); "
            f"refusing to replace it ({hint})"
        )
    foreign = _foreign_entry(out, None)
    if foreign is not None:
        raise UserError(f"{out}: holds {foreign}, which murso-edge did not write; refusing to replace it ({hint})")


def _check_kind(out: Path, stage: Path, kind: str | None) -> str | None:
    """The new output's kind; refuses replacing an output of another kind (a bundle over a quantize output)."""
    new = kind or kind_of(stage)
    old = _existing_kind(out)
    if new and old and new != old:
        raise UserError(f"{out}: holds a {old} output; refusing to replace it with a {new} output (choose another)")
    return new


@contextlib.contextmanager
def _locked(state: Path, out: Path) -> Iterator[None]:
    """Exclusive, non-blocking lock of one output; the lock file is re-checked so a removed one is never trusted."""
    for _ in range(5):
        state.mkdir(parents=True, exist_ok=True)
        lock = state / "lock"
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666 & ~_umask())
        except FileNotFoundError:
            continue  # the folder was removed by a run that just failed; make it again
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise UserError(
                f"another murso-edge run is writing {out} (lock {lock}); wait for it to finish or choose another output"
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        try:
            yield
        finally:
            os.close(fd)
        return
    raise UserError(f"{out}: could not take the output lock {state / 'lock'} (it keeps being removed)")


def _rmtree(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path, ignore_errors=True)


def _recover(out: Path, state: Path) -> None:
    """Finish a publish cut short between its two renames (the fallback without an atomic exchange).

    ``publishing.json`` names the complete new folder and where the previous output was moved; with ``out``
    missing, the new one is put in place (or, if it is gone, the previous one back). ``migrating.json`` is the
    journal of the link-style implementation: its version folder is moved into place as a real folder.
    """
    journal = _read_json(state / "publishing.json")
    if isinstance(journal, dict) and not os.path.lexists(out):
        for name in (journal.get("new"), journal.get("old")):
            cand = state / str(name or "")
            if name and re.match(r"^(stage|old)-\d+-[0-9a-f]+$", str(name)) and os.path.lexists(cand):
                os.rename(cand, out)
                break
    (state / "publishing.json").unlink(missing_ok=True)
    journal = _read_json(state / "migrating.json")
    if isinstance(journal, dict) and not os.path.lexists(out):
        target = state / str(journal.get("version", ""))
        meta = _version_meta(target) if _VERSION_RE.match(target.name) and target.is_dir() else None
        if meta is not None:
            _write_meta(state, target, meta)
            os.rename(target, out)
    (state / "migrating.json").unlink(missing_ok=True)


def _write_meta(state: Path, folder: Path, meta: dict[str, Any]) -> None:
    meta_path = _meta_path(state, folder)
    assert meta_path is not None
    with atomic_write(meta_path) as f:
        json.dump(meta, f, indent=1)


def _sweep(out: Path, state: Path) -> None:
    """Remove everything in the state folder but the lock and the current listing (caller holds the lock).

    That is staging folders and previous outputs of killed or finished runs, listings of folders gone, and the
    version folders of a link-style output once it has been replaced by a real folder.
    """
    keep = {"lock"}
    version = _link_version(out)
    if version is not None:
        keep |= {version.name, f"{version.name}.json"}
    elif _own_meta(out) is not None:
        meta_path = _meta_path(state, out)
        assert meta_path is not None
        keep.add(meta_path.name)
    for entry in state.iterdir():
        if entry.name not in keep:
            _rmtree(entry)


def _sweep_legacy(out: Path) -> None:
    """Staging folders of the previous implementation (``.NAME.tmp-PID``), and restore an ``.old-PID`` it stranded."""
    for entry in out.parent.glob(f".{glob_escape(out.name)}.*-*"):
        m = re.match(rf"^\.{re.escape(out.name)}\.(tmp|old)-(\d+)$", entry.name)
        if m is None or not entry.is_dir() or entry.is_symlink():
            continue
        if owner_alive(int(m[2]), entry.stat().st_mtime):
            continue
        if m[1] == "tmp":
            shutil.rmtree(entry, ignore_errors=True)
        elif not os.path.lexists(out):
            entry.rename(out)  # killed between its two renames: the previous output, put back
        elif kind_of(entry) is not None:
            shutil.rmtree(entry, ignore_errors=True)


def glob_escape(name: str) -> str:
    return re.sub(r"([*?[])", r"[\1]", name)


@functools.cache
def _renameat2() -> Any:
    """libc's renameat2, looked up once from the symbols already loaded into this process (``CDLL(None)``).

    Not ``ctypes.util.find_library``: that runs ``ldconfig -p`` in a child process, and a child forked while the
    output lock is held shares the lock until it execs, so a SIGKILL of this process in that instant left the lock
    taken for the next run (seen in the SIGKILL loop)."""
    try:
        return ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return None


def _renameat2_exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False where the system cannot."""
    fn = _renameat2()
    if fn is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM for the few system calls of a publish, so bookkeeping and link always agree."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    except (AttributeError, ValueError, OSError):
        yield
        return
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _publish(out: Path, state: Path, stage: Path, kind: str | None) -> None:
    """Make the complete stage the output folder ``out`` in one atomic step.

    The listing is recorded first, under the stage's inode (a rename keeps it), so whichever folder is at ``out``
    after a SIGKILL has its own listing. Then: a rename where ``out`` does not exist; otherwise one
    ``renameat2(RENAME_EXCHANGE)`` of the stage and the previous output (a folder, or the link of the link-style
    implementation), which leaves the previous one in the state folder for the sweep. Where the kernel or the file
    system has no exchange, two renames with a journal (``publishing.json``) that the next run completes.
    """
    meta = {
        "format": OUTPUT_FORMAT,
        "kind": kind,
        "files": _listing(stage),
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "pid": os.getpid(),
    }
    _write_meta(state, stage, meta)
    with _signals_deferred():
        if not os.path.lexists(out):
            os.rename(stage, out)
        elif not _renameat2_exchange(stage, out):
            old = state / f"old-{os.getpid()}-{secrets.token_hex(4)}"
            with atomic_write(state / "publishing.json") as f:
                json.dump({"new": stage.name, "old": old.name}, f)
            os.rename(out, old)
            os.rename(stage, out)
            (state / "publishing.json").unlink(missing_ok=True)
        _fsync_dir(out.parent)
        _fsync_dir(state)


@contextlib.contextmanager
def staged_dir(
    out: Path | str, inputs: Iterable[Path | str] = (), *, kind: str | None = None, overwrite: bool = False
) -> Iterator[Path]:
    """Yield an empty staging folder that replaces ``out`` atomically, only if the block succeeds.

    ``inputs``: paths the command reads (model, recipe, calibration, data roots, another stage's output); ``out``
    may not be, contain or lie inside any of them. ``kind`` names the output ("quantize", "bundle", ...; default:
    recognised from the content) so that an output of another kind is never replaced. ``overwrite`` allows
    replacing a non-empty folder murso-edge did not write (a ``--overwrite`` flag); files are never replaced.
    """
    out = Path(out)
    if out.name in ("", ".", ".."):
        raise UserError(f"{out}: not a usable output folder name")
    claim_output(out, folder=True)
    inputs = tuple(inputs)
    check_not_input(out, inputs)
    _check_target(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    state = state_dir(out)
    with _locked(state, out):
        _recover(out, state)
        _sweep(out, state)
        _sweep_legacy(out)
        check_not_input(out, inputs)
        _check_target(out, overwrite)
        stage = state / f"stage-{os.getpid()}-{secrets.token_hex(4)}"
        stage.mkdir()
        try:
            yield stage
            _publish(out, state, stage, _check_kind(out, stage, kind))
        except OSError as exc:
            _rmtree(stage)
            _reraise_naming(exc, out)
        except BaseException:
            _rmtree(stage)
            raise
        finally:
            _drop_state_if_unused(out, state)
        if state.is_dir():
            _sweep(out, state)


def _drop_state_if_unused(out: Path, state: Path) -> None:
    """A first run that failed leaves nothing behind: no version, so the state folder goes (lock file included)."""
    if current_version(out) is not None:
        return
    with contextlib.suppress(OSError):
        for entry in state.iterdir():
            if entry.name != "lock":
                _rmtree(entry)
        (state / "lock").unlink(missing_ok=True)
        state.rmdir()
