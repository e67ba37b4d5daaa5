"""Reliability campaign (issue 13) as tests: bad inputs, interruptions and tampering.

Each case asserts the exit code, the one-line message, and that nothing was lost (inputs intact, the previous
output complete) or left behind (no staging folders, no temp files). ``benchmarks/reliability_campaign.py`` runs
this file with ``MURSO_CAMPAIGN_LOG`` set and turns the recorded cases into the table of docs/reliability.md.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import typer
import yaml
from typer.testing import CliRunner

from murso_edge.board import runtime as board
from murso_edge.cli.common import user_errors
from murso_edge.cli.main import app
from murso_edge.errors import UserError
from murso_edge.export.signing import keygen, sign_bundle
from murso_edge.io import atomic_write, current_version, staged_dir, state_dir, sweep_stale_tmp

runner = CliRunner()
SRC = Path(__file__).resolve().parents[1] / "src"


# ----------------------------------------------------------------------------------------------- helpers


@pytest.fixture()
def record(request):
    """Append one campaign row (case, exit code, message, what was left) when MURSO_CAMPAIGN_LOG is set."""

    def _record(case: str, code: int, message: str, left: str) -> None:
        log = os.environ.get("MURSO_CAMPAIGN_LOG")
        if log:
            row = {"group": request.node.originalname, "case": case, "code": code, "message": message, "left": left}
            with open(log, "a") as f:
                f.write(json.dumps(row) + "\n")

    return _record


def cli(*args: str):
    r = runner.invoke(app, [str(a) for a in args])
    return r.exit_code, r.output


def one_error_line(output: str, prefix: str = "murso-edge: error:") -> str:
    lines = [ln for ln in output.splitlines() if ln.strip()]
    assert "Traceback" not in output, output
    errs = [ln for ln in lines if ln.startswith(prefix)]
    assert len(errs) == 1, output
    return errs[0]


def tree(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (links followed at the top) with a hash of its bytes: a snapshot to compare."""
    out = {}
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file():
            out[p.relative_to(folder).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def litter(folder: Path) -> list[str]:
    """Staging folders, previous outputs, temp files, journals and stale listings anywhere under ``folder``."""
    found = []
    for p in Path(folder).rglob("*"):
        n = p.name
        if n.endswith(".murso-tmp") or n.startswith(("stage-", "link-", "legacy-", "old-", "v-")):
            found.append(str(p))
        if n in ("migrating.json", "publishing.json"):
            found.append(str(p))
        if n.endswith(".murso-edge") and p.is_dir():
            listings = [q for q in p.iterdir() if q.name.startswith("out-")]
            if len(listings) > 1:
                found.append(f"{p}: {len(listings)} listings")
    return found


def state_entries(out: Path) -> list[str]:
    """What the state folder of a published output holds: the lock and the one listing of the folder at ``out``."""
    return sorted("out-*.json" if n.startswith("out-") else n for n in os.listdir(state_dir(out)))


def link_style_output(out: Path, tag: str) -> Path:
    """An output as murso-edge published it before issue 23: a symlink to ``.NAME.murso-edge/v-<ns>-<pid>/``."""
    from murso_edge.io import OUTPUT_FORMAT

    st = state_dir(out)
    version = st / "v-1-99999999"
    version.mkdir(parents=True)
    fake_quantize(version, tag)
    listing = {"format": OUTPUT_FORMAT, "kind": "quantize", "files": sorted(os.listdir(version))}
    (st / f"{version.name}.json").write_text(json.dumps(listing))
    (st / "lock").write_text("")
    out.symlink_to(f"{st.name}/{version.name}")
    return version


def fake_quantize(stage: Path, tag: str) -> None:
    (stage / "report.json").write_text(json.dumps({"recipe": {}, "int8": {}, "files": {}, "tag": tag}))
    (stage / "model_int8.onnx").write_text(tag)


def publish(out: Path, tag: str, **kw) -> None:
    with staged_dir(out, **kw) as stage:
        fake_quantize(stage, tag)


def tag_of(out: Path) -> str:
    return json.loads((out / "report.json").read_text())["tag"]


# ----------------------------------------------------------------------------------------------- staged_dir


def test_output_over_existing_file_refused(tmp_path, record):
    target = tmp_path / "out"
    target.write_text("precious")
    with pytest.raises(UserError, match="an existing file is where the output folder would go"):
        publish(target, "new")
    assert target.read_text() == "precious" and sorted(os.listdir(tmp_path)) == ["out"]
    record("output path is an existing file", 2, "an existing file is where the output folder would go", "file intact")


def test_output_over_foreign_folder_refused(tmp_path, record):
    models = tmp_path / "models"
    models.mkdir()
    (models / "reference-8bins.pt").write_bytes(b"weights")
    (models / "reference-8bins.card.json").write_text("{}")
    with pytest.raises(UserError, match="folder holds files murso-edge did not write"):
        publish(models, "new")
    assert tree(models) == {
        "reference-8bins.card.json": hashlib.sha256(b"{}").hexdigest(),
        "reference-8bins.pt": hashlib.sha256(b"weights").hexdigest(),
    }
    assert sorted(os.listdir(tmp_path)) == ["models"]
    record("output: models (holds the model and its card)", 2, "folder holds files murso-edge did not write", "intact")


@pytest.mark.parametrize(
    ("case", "out", "inp", "how"),
    [
        ("output equals an input folder", "data", "data", "is"),
        ("output contains the model file", "run", "run/model.pt", "contains"),
        ("output inside the data root", "data/out", "data", "lies inside"),
        ("output equals input through a symlink", "alias", "data", "is"),
    ],
)
def test_output_overlapping_input_refused(tmp_path, record, case, out, inp, how):
    (tmp_path / "data").mkdir()
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "model.pt").write_bytes(b"w")
    (tmp_path / "alias").symlink_to(tmp_path / "data")
    before = tree(tmp_path)
    with pytest.raises(UserError, match=f"the output {how} the input"):
        publish(tmp_path / out, "new", inputs=[tmp_path / inp])
    assert tree(tmp_path) == before and not litter(tmp_path)
    record(case, 2, f"the output {how} the input ...", "inputs intact")


def test_foreign_symlink_refused(tmp_path, record):
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "out").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(UserError, match="symbolic link murso-edge did not create"):
        publish(tmp_path / "out", "new")
    assert os.readlink(tmp_path / "out") == str(tmp_path / "elsewhere")
    record("output is a user's symlink", 2, "is a symbolic link murso-edge did not create", "link intact")


def test_own_output_replaced_without_litter(tmp_path, record):
    out = tmp_path / "int8"
    publish(out, "v1")
    publish(out, "v2")
    assert tag_of(out) == "v2" and not litter(tmp_path)
    assert out.is_dir() and not out.is_symlink() and current_version(out) == out
    assert sorted(os.listdir(tmp_path)) == sorted([out.name, state_dir(out).name])
    assert state_entries(out) == ["lock", "out-*.json"]
    record("re-run over its own output", 0, "-", "new output complete (a real folder), no litter")


def test_user_file_inside_own_output_refused(tmp_path, record):
    out = tmp_path / "int8"
    publish(out, "v1")
    (out / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="holds notes.txt, which murso-edge did not write"):
        publish(out, "v2")
    assert tag_of(out) == "v1" and (out / "notes.txt").read_text() == "mine" and not litter(tmp_path)
    record("user file added to an own output", 2, "holds notes.txt, which murso-edge did not write", "both intact")


def test_other_kind_of_output_refused(tmp_path, record):
    out = tmp_path / "int8"
    publish(out, "v1")
    want = "holds a quantize output; refusing to replace it with a bundle output"
    with pytest.raises(UserError, match=want), staged_dir(out) as stage:
        (stage / "manifest.json").write_text(json.dumps({"format": "murso-edge-bundle"}))
    assert tag_of(out) == "v1" and not litter(tmp_path)
    record("bundle written over a quantize output", 2, "holds a quantize output; refusing ... bundle", "intact")


@pytest.mark.parametrize("exchange", [True, False])
def test_legacy_plain_output_migrated(tmp_path, record, monkeypatch, exchange):
    import murso_edge.io as mio

    if not exchange:
        monkeypatch.setattr(mio, "_renameat2_exchange", lambda a, b: False)
    out = tmp_path / "int8"
    out.mkdir()
    fake_quantize(out, "legacy")
    (out / "gate-zu3eg").mkdir()
    (out / "gate-zu3eg" / "gate.json").write_text("{}")
    publish(out, "new")
    assert out.is_dir() and not out.is_symlink() and tag_of(out) == "new" and not litter(tmp_path)
    assert state_entries(out) == ["lock", "out-*.json"]
    record(f"legacy plain output folder ({'exchange' if exchange else 'journal'})", 0, "-", "replaced, no litter")


@pytest.mark.parametrize("exchange", [True, False])
def test_link_style_output_migrated_to_a_folder(tmp_path, record, monkeypatch, exchange):
    """An output published as a symlink (murso-edge before issue 23) becomes a real folder on the next run."""
    import murso_edge.io as mio

    if not exchange:
        monkeypatch.setattr(mio, "_renameat2_exchange", lambda a, b: False)
    out = tmp_path / "int8"
    link_style_output(out, "linked")
    assert out.is_symlink() and tag_of(out) == "linked"
    publish(out, "new")
    assert out.is_dir() and not out.is_symlink() and tag_of(out) == "new" and not litter(tmp_path)
    assert state_entries(out) == ["lock", "out-*.json"]
    assert sorted(os.listdir(tmp_path)) == sorted([out.name, state_dir(out).name])
    how = "exchange" if exchange else "journal"
    record(f"link-style output of murso-edge <= issue 23 ({how})", 0, "-", "now a real folder, no litter")


def test_output_broken_by_an_old_gate_is_replaced(tmp_path, record):
    """A gate before issue 23 wrote gate.json, gate.md and junit.xml into the quantize output it was pointed at; the
    next quantize refused that output for ever ("holds junit.xml"). Those three files are murso-edge's own."""
    out = tmp_path / "int8"
    version = link_style_output(out, "v1")
    (version / "gate.json").write_text(json.dumps({"passed": True, "checks": []}))
    (version / "gate.md").write_text("| check |")
    (version / "junit.xml").write_text("<testsuite/>")
    publish(out, "v2")
    assert tag_of(out) == "v2" and sorted(os.listdir(out)) == ["model_int8.onnx", "report.json"]
    (out / "junit.xml").write_text("<testsuite/>")  # without gate.json it is a user's file
    with pytest.raises(UserError, match="holds junit.xml"):
        publish(out, "v3")
    record("output holding an old gate's gate.json/gate.md/junit.xml", 0, "-", "replaced (a lone junit.xml: refused)")


def test_user_file_in_link_style_output_refused(tmp_path, record):
    out = tmp_path / "int8"
    version = link_style_output(out, "linked")
    (version / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="holds notes.txt, which murso-edge did not write"):
        publish(out, "new")
    assert out.is_symlink() and tag_of(out) == "linked" and (out / "notes.txt").read_text() == "mine"
    record("user file added to a link-style output", 2, "holds notes.txt, which murso-edge did not write", "intact")


def test_legacy_output_with_user_file_refused(tmp_path, record):
    out = tmp_path / "int8"
    out.mkdir()
    fake_quantize(out, "legacy")
    (out / "thesis.tex").write_text("x")
    with pytest.raises(UserError, match="holds thesis.tex"):
        publish(out, "new")
    assert tag_of(out) == "legacy" and (out / "thesis.tex").exists() and not litter(tmp_path)
    record("legacy output holding a user file", 2, "holds thesis.tex, which murso-edge did not write", "intact")


def test_interrupted_migration_journal_completed(tmp_path, record):
    """The link-style implementation killed between its two renames: the next run moves the version into place."""
    out = tmp_path / "int8"
    version = link_style_output(out, "v1")
    out.unlink()  # the state a SIGKILL between 'move old away' and 'link new' left
    (state_dir(out) / "migrating.json").write_text(json.dumps({"version": version.name}))
    with pytest.raises(RuntimeError), staged_dir(out):
        raise RuntimeError("fails after recovery")
    assert tag_of(out) == "v1" and out.is_dir() and not out.is_symlink() and not litter(tmp_path)
    record("kill during a link-style migration, next run fails", 1, "(writer's own error)", "output restored")


@pytest.mark.parametrize("renamed", [0, 1])
def test_kill_between_fallback_renames_completed(tmp_path, record, renamed):
    """Without RENAME_EXCHANGE a publish is two renames under a journal: a SIGKILL before the first leaves the old
    output (the stage is swept), one between them leaves no ``out``, and the next run puts the new one in place
    before anything else, even if that run then fails."""
    import murso_edge.io as mio

    out = tmp_path / "int8"
    publish(out, "v1")
    st = state_dir(out)
    stage = st / "stage-99999999-0000000a"
    stage.mkdir()
    fake_quantize(stage, "v2")
    mio._write_meta(st, stage, {"format": mio.OUTPUT_FORMAT, "kind": "quantize", "files": sorted(os.listdir(stage))})
    old = st / "old-99999999-0000000b"
    (st / "publishing.json").write_text(json.dumps({"new": stage.name, "old": old.name}))
    if renamed:
        os.rename(out, old)  # the state a SIGKILL between the two renames leaves
    with pytest.raises(RuntimeError), staged_dir(out):
        raise RuntimeError("fails after recovery")
    assert tag_of(out) == ("v2" if renamed else "v1") and not litter(tmp_path)
    assert state_entries(out) == ["lock", "out-*.json"]
    when = "between the two renames" if renamed else "before the first rename"
    record(f"kill {when} of a fallback publish", 1, "(writer's own error)", f"{'new' if renamed else 'old'} output")


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_failed_run_keeps_previous_output(tmp_path, record, exc):
    out = tmp_path / "int8"
    publish(out, "v1")
    with pytest.raises(type(exc)), staged_dir(out) as stage:
        fake_quantize(stage, "half")
        raise exc
    assert tag_of(out) == "v1" and not litter(tmp_path)
    first = tmp_path / "first"
    with pytest.raises(type(exc)), staged_dir(first) as stage:
        (stage / "x").write_text("1")
        raise exc
    assert sorted(os.listdir(tmp_path)) == sorted(["int8", state_dir(out).name])
    record(f"{type(exc).__name__} inside the writer", 1, "-", "previous output kept; a first run leaves nothing")


def test_concurrent_writer_refused(tmp_path, record):
    out = tmp_path / "int8"
    publish(out, "v1")
    with staged_dir(out) as stage:
        fake_quantize(stage, "v2")
        with pytest.raises(UserError, match=f"another murso-edge run is writing {out}"):
            publish(out, "v3")
    assert tag_of(out) == "v2" and not litter(tmp_path)
    record("two concurrent writers of one output", 2, "another murso-edge run is writing OUT", "first run's output")


def test_stale_staging_of_killed_runs_removed(tmp_path, record):
    out = tmp_path / "int8"
    publish(out, "v1")
    st = state_dir(out)
    (st / "stage-99999999-deadbeef").mkdir()
    (st / "stage-99999999-deadbeef" / "big.onnx").write_bytes(b"x" * 1000)
    (st / "v-1-99999999").mkdir()
    (st / "link-99999999-00").symlink_to("nowhere")
    legacy_stage = tmp_path / f".{out.name}.tmp-99999999"
    legacy_stage.mkdir()
    publish(out, "v2")
    assert not litter(tmp_path) and not legacy_stage.exists() and tag_of(out) == "v2"
    record("staging left by SIGKILLed runs (new and old naming)", 0, "-", "removed by the next run")


def test_stranded_old_output_restored(tmp_path, record):
    """The previous implementation, killed between its renames, left only ``.NAME.old-PID``: it is put back."""
    out = tmp_path / "int8"
    old = tmp_path / f".{out.name}.old-99999999"
    old.mkdir()
    fake_quantize(old, "stranded")
    with pytest.raises(RuntimeError), staged_dir(out):
        raise RuntimeError("fails")
    assert tag_of(out) == "stranded" and not old.exists()
    record("'.NAME.old-PID' stranded by the old implementation", 1, "-", "restored as the output")


def test_atomic_write_temp_files_of_dead_writers_removed(tmp_path, record):
    dead = tmp_path / ".last.pt.99999999-0badf00d.murso-tmp"
    dead.write_bytes(b"x" * 100)
    alive = tmp_path / f".last.pt.{os.getpid()}-0badf00d.murso-tmp"
    alive.write_bytes(b"x")
    legacy = tmp_path / ".last.pt.ab12cd34.tmp"
    legacy.write_bytes(b"x")
    (tmp_path / "last.pt").write_bytes(b"old")
    os.utime(legacy, (time.time() - 7200, time.time() - 7200))
    with atomic_write(tmp_path / "last.pt", "wb") as f:
        f.write(b"new")
    assert not dead.exists() and not legacy.exists() and alive.exists()
    alive.unlink()
    assert sweep_stale_tmp(tmp_path) == [] and (tmp_path / "last.pt").read_bytes() == b"new"
    record("temp files of SIGKILLed checkpoint writes", 0, "-", "removed by the next write")


def test_atomic_write_names_path_on_disk_full(tmp_path, record):
    target = tmp_path / "m.json"
    with pytest.raises(OSError) as info, atomic_write(target) as f:
        f.write("x")
        raise OSError(errno.ENOSPC, "No space left on device")
    assert info.value.filename == str(target) and os.listdir(tmp_path) == []
    record("disk full while writing a file", 2, f"{target.name}: No space left on device", "nothing")


# A small writer for the kill loop: it publishes versions as fast as it can, each with several files that all
# carry the version number, so that a mixed or partial output is visible. It imports only murso_edge.io.
WRITER = r"""
import sys, time, types
pkg = types.ModuleType("murso_edge"); pkg.__path__ = [sys.argv[1] + "/murso_edge"]; sys.modules["murso_edge"] = pkg
import os
import murso_edge.io as mio
from murso_edge.io import staged_dir
if os.environ.get("MURSO_NO_EXCHANGE"):  # the journalled fallback of file systems without RENAME_EXCHANGE
    mio._renameat2_exchange = lambda a, b: False
out, start = sys.argv[2], int(sys.argv[3])
print("ready", flush=True)
for v in range(start, start + 10**6):
    with staged_dir(out) as stage:
        for i in range(6):
            (stage / f"part{i}.txt").write_text(str(v) * 2000)
        (stage / "done.txt").write_text(str(v))
"""


def _complete_version(out: Path) -> int:
    """The version number of a complete output; fails on a missing, partial or mixed one."""
    files = sorted(p.name for p in out.iterdir())
    assert files == sorted([*(f"part{i}.txt" for i in range(6)), "done.txt"]), files
    v = int((out / "done.txt").read_text())
    assert all((out / f"part{i}.txt").read_text() == str(v) * 2000 for i in range(6))
    return v


@pytest.mark.slow
@pytest.mark.parametrize("exchange", [True, False])
def test_sigkill_at_random_times_leaves_old_or_new(tmp_path, record, exchange):
    out = tmp_path / "out"
    rng = random.Random(13)
    last, kills, between = -1, 0, 0
    env = {**os.environ, "MURSO_NO_EXCHANGE": "" if exchange else "1"}
    for it in range(24):
        p = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(SRC), str(out), str((it + 1) * 10**6)],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert p.stdout.readline().strip() == "ready"
        if it == 0:
            while current_version(out) is None:  # the first output must exist before "neither" can be judged
                time.sleep(0.005)
        time.sleep(rng.uniform(0.0, 0.25))
        p.send_signal(signal.SIGKILL)
        p.wait()
        kills += 1
        assert out.is_dir() or not exchange  # with the exchange there is no instant without an output
        if not out.exists():  # killed between the fallback's two renames: the next run completes the publish first
            assert (state_dir(out) / "publishing.json").is_file()
            between += 1
            with pytest.raises(RuntimeError), staged_dir(out):
                raise RuntimeError("the next run fails, after recovery")
        assert not out.is_symlink()
        v = _complete_version(out)  # raises unless out is one complete version
        assert v >= last
        last = v
    with staged_dir(out) as stage:  # the next run cleans up what the kills left
        for i in range(6):
            (stage / f"part{i}.txt").write_text("7" * 2000)
        (stage / "done.txt").write_text("7")
    assert _complete_version(out) == 7 and not litter(tmp_path)
    assert sorted(os.listdir(tmp_path)) == sorted(["out", state_dir(out).name])
    how = "RENAME_EXCHANGE" if exchange else f"journalled fallback, {between} kills between its renames"
    record(f"SIGKILL at random times during publishing ({kills} kills, {how})", -9, "-", f"{kills}/{kills} old or new")


# ----------------------------------------------------------------------------------------------- CLI error path


def _app(fn) -> typer.Typer:
    a = typer.Typer()
    a.command()(user_errors(fn))
    a.command("other")(lambda: None)
    return a


@pytest.mark.parametrize(
    ("case", "exc", "want"),
    [
        ("read-only output folder", PermissionError(13, "Permission denied", "/ro/out"), "/ro/out: Permission denied"),
        ("read-only file system", OSError(errno.EROFS, "Read-only file system", "/mnt/x"), "/mnt/x: Read-only"),
        ("disk full", OSError(errno.ENOSPC, "No space left on device", "/d/m.onnx"), "/d/m.onnx: No space left"),
        ("folder where a file is expected", IsADirectoryError(21, "Is a directory", "/a/b"), "/a/b: Is a directory"),
        ("file where a folder is expected", NotADirectoryError(20, "Not a directory", "/f/x"), "/f/x: Not a directory"),
        ("missing path", FileNotFoundError(2, "No such file or directory", "/nope"), "/nope: No such file"),
        (
            "rename across devices",
            OSError(errno.EXDEV, "Invalid cross-device link", "/a", None, "/b"),
            "/a -> /b: Invalid",
        ),
    ],
)
def test_os_errors_on_user_paths_are_one_line(record, case, exc, want):
    def cmd() -> None:
        raise exc

    r = CliRunner().invoke(_app(cmd), ["cmd"])
    line = one_error_line(r.output)
    assert r.exit_code == 2 and want in line
    record(case, r.exit_code, line, "-")


def test_unexpected_exception_keeps_traceback(record):
    def cmd() -> None:
        raise ZeroDivisionError("a bug")

    r = CliRunner().invoke(_app(cmd), ["cmd"])
    assert r.exit_code == 1 and isinstance(r.exception, ZeroDivisionError)
    record("unexpected exception (a bug)", 1, "traceback kept (bug report)", "-")


@pytest.mark.parametrize(
    ("sig", "code", "msg"), [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "SIGTERM")]
)
def test_signals_clean_up_and_exit(tmp_path, record, sig, code, msg):
    out = tmp_path / "int8"
    publish(out, "v1")

    def cmd() -> None:
        with staged_dir(out) as stage:
            fake_quantize(stage, "half")
            os.kill(os.getpid(), sig)
            time.sleep(5)

    # A process started in the background by a non-interactive shell (nohup, `cmd &`, some CI runners) inherits
    # SIGINT as ignored; give the test process Python's own Ctrl-C handler, as an interactive run has.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        r = CliRunner().invoke(_app(cmd), ["cmd"])
    finally:
        signal.signal(signal.SIGINT, previous)
    assert r.exit_code == code and f"murso-edge: interrupted{' (SIGTERM)' if code == 143 else ''}" in r.output
    assert tag_of(out) == "v1" and not litter(tmp_path)
    record(f"{sig.name} while writing an output", code, f"murso-edge: {msg}", "previous output, no litter")


@pytest.mark.slow
def test_sigterm_real_cli_process(tmp_path, record):
    out = tmp_path / "syn"
    p = subprocess.Popen(
        [sys.executable, "-m", "murso_edge.cli.main", "synth", "--out", str(out), "--n", "100000", "--size", "64x40"],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    deadline = time.time() + 120
    while not state_dir(out).exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143 and "murso-edge: interrupted (SIGTERM)" in err and "Traceback" not in err
    assert os.listdir(tmp_path) == []
    record("SIGTERM during 'synth' (a real process)", 143, "murso-edge: interrupted (SIGTERM)", "nothing")


# ----------------------------------------------------------------------------------------------- data


@pytest.fixture(scope="module")
def speed_src(tmp_path_factory):
    d = tmp_path_factory.mktemp("speed_src")
    code, out = cli("synth", "--out", d / "speed", "--n", "4", "--seed", "3", "--size", "64x40")
    assert code == 0, out
    return d / "speed"


@pytest.fixture()
def speed(tmp_path, speed_src):
    import shutil

    shutil.copytree(speed_src, tmp_path / "speed")  # a plain copy: the user's data set
    return tmp_path / "speed"


def _edit_label(root: Path, i: int, key: str, value) -> None:
    labels = json.loads((root / "train.json").read_text())
    labels[i][key] = value
    (root / "train.json").write_text(json.dumps(labels))


LABEL_CASES = [
    ("filename absolute", "filename", "/etc/passwd", "is absolute or leaves the image folder"),
    ("filename climbs out", "filename", "../../train.json", "is absolute or leaves the image folder"),
    ("filename climbs out (backslash)", "filename", "..\\..\\x.jpg", "is absolute or leaves the image folder"),
    ("filename empty", "filename", "", "must be a non-empty string"),
    ("filename a number", "filename", 7, "must be a non-empty string"),
    ("quaternion NaN", "q_vbs2tango", [float("nan"), 0, 0, 0], "'q_vbs2tango' is not finite"),
    ("quaternion Inf", "q_vbs2tango", [float("inf"), 0, 0, 0], "'q_vbs2tango' is not finite"),
    ("position NaN", "r_Vo2To_vbs_true", [0, 0, float("nan")], "'r_Vo2To_vbs_true' is not finite"),
    ("position -Inf", "r_Vo2To_vbs_true", [0, float("-inf"), 5], "'r_Vo2To_vbs_true' is not finite"),
    ("quaternion of norm 2", "q_vbs2tango", [2, 0, 0, 0], "is not a unit quaternion"),
    ("quaternion 3 numbers", "q_vbs2tango", [1, 0, 0], "must be 4 numbers"),
    ("position behind the camera", "r_Vo2To_vbs_true", [0, 0, -5], "z <= 0"),
]


@pytest.mark.parametrize(("case", "key", "value", "want"), LABEL_CASES)
def test_bad_labels_refused(tiny_checkpoint, speed, record, case, key, value, want):
    labels_json = speed / "train.json"
    _edit_label(speed, 1, key, value)
    before = tree(speed)
    code, out = cli("evaluate", "--model", tiny_checkpoint, "--data", speed, "--split", "train", "--json", "m.json")
    line = one_error_line(out)
    assert code == 2 and "train.json: entry 1" in line and want in line, line
    assert tree(speed) == before and not Path("m.json").exists() and labels_json.exists()
    record(f"label {case}", code, line.split("entry 1", 1)[1][:90], "nothing written")


def test_duplicate_label_refused(tiny_checkpoint, speed, record):
    labels = json.loads((speed / "train.json").read_text())
    labels[2]["filename"] = labels[0]["filename"]
    (speed / "train.json").write_text(json.dumps(labels))
    code, out = cli("evaluate", "--model", tiny_checkpoint, "--data", speed, "--split", "train")
    line = one_error_line(out)
    assert code == 2 and "duplicate of entry 0" in line
    record("label file names one image twice", code, "entry 2 (...): duplicate of entry 0", "-")


def _corrupt_image(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "text":
        path.write_text("not an image at all")


@pytest.mark.parametrize(
    ("how", "want"),
    [("truncated", "truncated JPEG"), ("empty", "empty image file"), ("text", "not a readable image")],
)
def test_bad_images_refused(tiny_checkpoint, speed, record, how, want):
    img = sorted((speed / "images" / "train").iterdir())[2]
    _corrupt_image(img, how)
    code, out = cli("evaluate", "--model", tiny_checkpoint, "--data", speed, "--split", "train")
    line = one_error_line(out)
    assert code == 2 and img.name in line and want in line, line
    record(f"{how} JPEG in the data set", code, f"{img.name}: {want}", "-")


def test_truncated_png_refused(tmp_path, record):
    import cv2

    p = tmp_path / "a.png"
    cv2.imwrite(str(p), np.full((40, 64), 128, np.uint8))
    p.write_bytes(p.read_bytes()[:-20])
    with pytest.raises(board.ImageError, match="truncated PNG"):
        board.decode_image(p, grayscale=True)
    record("truncated PNG", 2, "truncated PNG (no IEND chunk)", "-")


@pytest.mark.parametrize(
    ("case", "size", "want"),
    [
        ("synth --size 0x0", "0x0", "each side must be 16 to 8192 pixels"),
        ("synth --size -64x40", "-64x40", "each side must be 16 to 8192 pixels"),
        ("synth --size 99999x10", "99999x10", "each side must be 16 to 8192 pixels"),
        ("synth --size 8192x8192", "8192x8192", "more than 9,216,000 pixels"),
    ],
)
def test_synth_size_bounds(tmp_path, record, case, size, want):
    code, out = cli("synth", "--out", tmp_path / "syn", "--n", "2", "--size", size)
    line = one_error_line(out)
    assert code == 2 and want in line and os.listdir(tmp_path) == []
    record(case, code, line.removeprefix("murso-edge: error: "), "nothing")


def test_synth_into_existing_file_and_foreign_folder(tmp_path, record):
    (tmp_path / "f").write_text("keep")
    code, out = cli("synth", "--out", tmp_path / "f", "--n", "2", "--size", "64x40")
    assert code == 2 and "an existing file" in one_error_line(out) and (tmp_path / "f").read_text() == "keep"
    record("synth --out an existing file", code, "an existing file is where the output folder would go", "intact")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "thesis.pdf").write_bytes(b"%PDF")
    code, out = cli("synth", "--out", tmp_path / "d", "--n", "2", "--size", "64x40")
    assert code == 2 and "did not write" in one_error_line(out) and os.listdir(tmp_path / "d") == ["thesis.pdf"]
    record("synth --out a folder of user files", code, "folder holds files murso-edge did not write", "intact")


def test_synth_second_split_keeps_first(tmp_path, record):
    root = tmp_path / "syn"
    assert cli("synth", "--out", root, "--n", "2", "--size", "64x40", "--split", "train")[0] == 0
    assert cli("synth", "--out", root, "--n", "3", "--size", "64x40", "--split", "test", "--seed", "3")[0] == 0
    assert len(json.loads((root / "train.json").read_text())) == 2
    assert len(json.loads((root / "test.json").read_text())) == 3
    assert len(list((root / "images" / "train").iterdir())) == 2 and not litter(tmp_path)
    record("synth a second split into the same folder", 0, "-", "both splits, no litter")


def _sub(tmp_path: Path, rows: list[list]) -> Path:
    p = tmp_path / "sub.csv"
    p.write_text("\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    return p


@pytest.mark.parametrize(
    ("case", "mutate", "want"),
    [
        ("NaN in qw", lambda r: r[0].__setitem__(1, "nan"), "pose is not finite"),
        ("NaN in qz", lambda r: r[0].__setitem__(4, "NaN"), "pose is not finite"),
        ("Inf in x", lambda r: r[0].__setitem__(5, "inf"), "pose is not finite"),
        ("-Inf in z", lambda r: r[0].__setitem__(7, "-inf"), "pose is not finite"),
        ("zero quaternion", lambda r: r[0].__setitem__(slice(1, 5), ["0", "0", "0", "0"]), "zero quaternion"),
        ("7 columns", lambda r: r[0].pop(), "expected 8 columns"),
        ("duplicate row", lambda r: r.append(list(r[0])), "duplicate file name"),
        ("non-numeric", lambda r: r[0].__setitem__(2, "abc"), "non-numeric pose"),
    ],
)
def test_bad_submission_refused(speed, tmp_path, record, case, mutate, want):
    labels = json.loads((speed / "train.json").read_text())
    rows = [[e["filename"], *e["q_vbs2tango"], *e["r_Vo2To_vbs_true"]] for e in labels]
    mutate(rows)
    code, out = cli("score", "--submission", _sub(tmp_path, rows), "--labels", speed / "train.json", "--json", "s.json")
    line = one_error_line(out)
    assert code == 2 and want in line and not Path("s.json").exists()
    record(f"submission: {case}", code, want, "nothing written")


@pytest.mark.parametrize(
    ("case", "data", "want"),
    [
        ("binary file", bytes(range(256)) * 4, "binary file, not a submission CSV"),
        ("Latin-1 text", "café,1,0,0,0,0,0,5\n".encode("latin-1"), "not a UTF-8 text file"),
        ("empty file", b"", "empty submission"),
    ],
)
def test_unreadable_submission_refused(speed, tmp_path, record, case, data, want):
    p = tmp_path / "sub.csv"
    p.write_bytes(data)
    code, out = cli("score", "--submission", p, "--labels", speed / "train.json")
    line = one_error_line(out)
    assert code == 2 and want in line
    record(f"submission: {case}", code, want, "-")


def test_nan_in_score_labels_refused(speed, tmp_path, record):
    labels = json.loads((speed / "train.json").read_text())
    rows = [[e["filename"], *e["q_vbs2tango"], *e["r_Vo2To_vbs_true"]] for e in labels]
    _edit_label(speed, 0, "q_vbs2tango", [float("nan"), 0, 0, 0])
    code, out = cli("score", "--submission", _sub(tmp_path, rows), "--labels", speed / "train.json")
    line = one_error_line(out)
    assert code == 2 and "entry 0" in line and "not finite" in line
    record("score labels hold NaN", code, "entry 0 (...): 'q_vbs2tango' is not finite", "-")


def test_esa_score_refuses_non_finite(record):
    from murso_edge.metrics import esa_score

    q = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    t = np.array([[0, 0, 5.0], [0, 0, 6.0]])
    bad = q.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="predicted pose of image 1 is not finite"):
        esa_score(q, t, bad, t)
    with pytest.raises(ValueError, match="ground-truth pose of image 0 has a zero position"):
        esa_score(q, np.zeros_like(t), q, t)
    record("esa_score given a NaN prediction", 2, "predicted pose of image 1 is not finite (NaN/Inf)", "-")


def test_evaluate_json_over_model_refused(tiny_checkpoint, tmp_path, record):
    import shutil

    model = tmp_path / "m.pt"
    shutil.copy(tiny_checkpoint, model)
    before = model.read_bytes()
    code, out = cli("evaluate", "--model", model, "--n", "2", "--json", model)
    line = one_error_line(out)
    assert code == 2 and "--json would replace the input" in line and model.read_bytes() == before
    record("evaluate --json names the model", code, "--json would replace the input ...", "model intact")


def test_calibration_size_bounded(tmp_path, record):
    from murso_edge.compress.calibration import CalibrationSet
    from murso_edge.config import load_config

    p = tmp_path / "cal.yaml"
    p.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 100_000_000}))
    with pytest.raises(UserError, match="field 'n'.*less than or equal to 10000"):
        load_config(CalibrationSet, p)
    record("calibration set of 100,000,000 images", 2, "field 'n': less than or equal to 10000", "-")


def test_calib_list_n_bounded(speed, tmp_path, record):
    code, out = cli("calib-list", "--data", speed, "--n", "100000000", "--out", tmp_path / "c.yaml")
    line = one_error_line(out)
    assert code == 2 and "must be between 1 and 4" in line and not (tmp_path / "c.yaml").exists()
    record("calib-list --n 100000000", code, "--n 100000000: must be between 1 and 4", "nothing")


def test_calibration_progress_without_a_terminal(capsys):
    from murso_edge.compress.calibration import PoseCalibrationReader
    from murso_edge.data.geometry import Camera
    from murso_edge.data.synthetic import SyntheticDataset
    from murso_edge.model.checkpoint import Preprocessing

    data = SyntheticDataset(2, 3, Camera.speed().resized(64, 40))
    reader = PoseCalibrationReader(data, Preprocessing(input_width=64, input_height=40), batch_size=2)
    while reader.get_next() is not None:
        pass
    assert "calibrate: 3/3 images" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------- board runtime


def _tiny_model(nan: bool = False) -> bytes:
    from onnx import TensorProto, helper, numpy_helper

    w_q = numpy_helper.from_array(np.array([[0.1, 0, 0, 0], [0, 0.1, 0, 0], [0, 0, 0.1, 0]], np.float32), "wq")
    b_q = numpy_helper.from_array(np.array([1.0, 0, 0, 0], np.float32), "bq")
    w_t = numpy_helper.from_array(np.eye(3, dtype=np.float32) * (np.nan if nan else 0.5), "wt")
    b_t = numpy_helper.from_array(np.array([0, 0, 10.0], np.float32), "bt")
    nodes = [
        helper.make_node("GlobalAveragePool", ["image"], ["gap"]),
        helper.make_node("Flatten", ["gap"], ["flat"]),
        helper.make_node("Gemm", ["flat", "wq", "bq"], ["quaternion"]),
        helper.make_node("Gemm", ["flat", "wt", "bt"], ["position"]),
    ]
    g = helper.make_graph(
        nodes,
        "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["b", 3, 40, 64])],
        [
            helper.make_tensor_value_info("position", TensorProto.FLOAT, ["b", 3]),
            helper.make_tensor_value_info("quaternion", TensorProto.FLOAT, ["b", 4]),
        ],
        [w_q, b_q, w_t, b_t],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m.SerializeToString()


PRE = {"input_width": 64, "input_height": 40, "grayscale_to_rgb": True, "mean": [0.5] * 3, "std": [0.25] * 3}


def _write_manifest(bundle: Path, seal: bool = True, **extra) -> dict:
    files = {
        p.name: {"bytes": p.stat().st_size, "sha256": board.sha256_file(p)}
        for p in sorted(bundle.iterdir())
        if p.name != "manifest.json"
    }
    man = {"format": "murso-edge-bundle", "format_version": 1, "model": "model.onnx", "files": files, **extra}
    if seal:
        man = board.seal_manifest(man)
    (bundle / "manifest.json").write_text(json.dumps(man, indent=2))
    return man


@pytest.fixture()
def bundle(tmp_path):
    import cv2

    b = tmp_path / "bundle"
    b.mkdir()
    (b / "model.onnx").write_bytes(_tiny_model())
    (b / "preprocess.json").write_text(json.dumps(PRE))
    (b / "run.py").write_bytes(Path(board.__file__).read_bytes())
    _write_manifest(b)
    imgs = tmp_path / "images"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(imgs / f"img{i}.jpg"), rng.integers(0, 255, (40, 64), dtype=np.uint8))
    key, pub, _ = keygen(tmp_path / "board.key")
    return {"dir": b, "images": imgs, "key": key, "pub": pub, "root": tmp_path}


def run_board(capsys, *args) -> tuple[int, str, str]:
    try:
        code = board.main([str(a) for a in args])
    except SystemExit as exc:  # argparse's own errors
        code = int(exc.code)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def board_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("run.py: error:") and "Traceback" not in err, err
    return lines[0]


def test_board_runs_and_prints_digest(bundle, capsys, record):
    out = bundle["root"] / "sub.csv"
    code, stdout, err = run_board(capsys, "--bundle", bundle["dir"], "--images", bundle["images"], "--out", out)
    man = json.loads((bundle["dir"] / "manifest.json").read_text())
    assert code == 0 and f"bundle digest: {man['bundle_digest']}" in stdout and err == ""
    assert len(out.read_text().splitlines()) == 3 and not litter(bundle["root"])
    record("run.py on a good bundle", 0, "bundle digest: sha256:... printed", "submission CSV")


def _swap_model(b: Path, reseal: bool) -> None:
    data = _tiny_model().replace(b"tiny", b"evil")
    (b / "model.onnx").write_bytes(data)
    man = json.loads((b / "manifest.json").read_text())
    man["files"]["model.onnx"] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    if reseal:
        man = {**board.seal_manifest(man), **({"signature": man["signature"]} if "signature" in man else {})}
    (b / "manifest.json").write_text(json.dumps(man))


def test_signed_bundle_accepted_and_tampering_refused(bundle, capsys, record):
    b, key, out = bundle["dir"], bundle["pub"], bundle["root"] / "sub.csv"
    sign_bundle(b, bundle["key"])
    code, stdout, _ = run_board(capsys, "--bundle", b, "--verify-only", "--trust", key)
    assert code == 0 and "signature valid" in stdout
    record("signed bundle, --trust KEY", 0, "signature valid", "-")
    _swap_model(b, reseal=True)  # the attacker rewrites the hash and the digest; the signature cannot follow
    code, _, err = run_board(capsys, "--bundle", b, "--images", bundle["images"], "--out", out, "--trust", key)
    assert code == 2 and "signature does not match the bundle digest" in board_error(err) and not out.exists()
    record("swapped model, hash and digest rewritten, --trust", 2, "signature does not match (tampered)", "no CSV")


def test_unsigned_and_wrongly_signed_refused_with_trust(bundle, capsys, record):
    b, key = bundle["dir"], bundle["pub"]
    code, _, err = run_board(capsys, "--bundle", b, "--verify-only", "--trust", key)
    assert code == 2 and "not signed" in board_error(err)
    record("unsigned bundle, --trust KEY", 2, "the bundle is not signed, and --trust requires ...", "-")
    other, _, _ = keygen(bundle["root"] / "other.key")
    sign_bundle(b, other)
    code, _, err = run_board(capsys, "--bundle", b, "--verify-only", "--trust", key)
    assert code == 2 and "not with the trusted key" in board_error(err)
    record("bundle signed with another key", 2, "signed with key X, not with the trusted key Y", "-")
    sign_bundle(b, bundle["key"])
    man = json.loads((b / "manifest.json").read_text())
    man["signature"]["value"] = "0" * 128
    (b / "manifest.json").write_text(json.dumps(man))
    code, _, err = run_board(capsys, "--bundle", b, "--verify-only", "--trust", key)
    assert code == 2 and "signature does not match" in board_error(err)
    record("forged signature value", 2, "signature does not match the bundle digest", "-")


def test_swapped_model_without_reseal_detected(bundle, capsys, record):
    _swap_model(bundle["dir"], reseal=False)
    code, _, err = run_board(capsys, "--bundle", bundle["dir"], "--verify-only")
    assert code == 2 and "bundle_digest does not match" in board_error(err)
    record("swapped model, hash rewritten, digest not", 2, "bundle_digest does not match (corrupted manifest)", "-")


def test_pinned_digest(bundle, capsys, record):
    _swap_model(bundle["dir"], reseal=True)
    code, _, err = run_board(capsys, "--bundle", bundle["dir"], "--verify-only", "--digest", "sha256:" + "ab" * 32)
    assert code == 2 and "is not the expected" in board_error(err)
    record("--digest pinned, bundle re-sealed by someone else", 2, "bundle digest X is not the expected Y", "-")


MANIFEST_CASES = [
    ("files: {} (verifies nothing)", lambda m: m.__setitem__("files", {}), "lists nothing to verify"),
    ("files a list", lambda m: m.__setitem__("files", ["model.onnx"]), "lists nothing to verify"),
    ("model not hashed", lambda m: m["files"].pop("model.onnx"), "the model file 'model.onnx' is not among"),
    ("model outside the list", lambda m: m.__setitem__("model", "other.onnx"), "'other.onnx' is not among"),
    ("preprocess.json not hashed", lambda m: m["files"].pop("preprocess.json"), "pre-processing file"),
    ("file name climbs out", lambda m: m["files"].__setitem__("../x", m["files"]["run.py"]), "not a plain file name"),
    ("file name absolute", lambda m: m["files"].__setitem__("/etc/x", m["files"]["run.py"]), "not a plain file name"),
    ("sha256 not hex", lambda m: m["files"]["run.py"].__setitem__("sha256", "xyz"), "not a sha256 hex digest"),
    ("bytes negative", lambda m: m["files"]["run.py"].__setitem__("bytes", -1), "non-negative integer"),
    ("bytes wrong", lambda m: m["files"]["run.py"].__setitem__("bytes", 5), "the manifest says 5"),
    ("wrong format", lambda m: m.__setitem__("format", "zip"), "is not 'murso-edge-bundle'"),
    ("entry not a mapping", lambda m: m["files"].__setitem__("run.py", "abc"), "must be a mapping"),
    ("listed file missing", lambda m: m["files"].__setitem__("gone.bin", m["files"]["run.py"]), "listed in the"),
]


@pytest.mark.parametrize(("case", "mutate", "want"), MANIFEST_CASES)
def test_malformed_manifest_refused(bundle, capsys, record, case, mutate, want):
    b = bundle["dir"]
    man = json.loads((b / "manifest.json").read_text())
    mutate(man)
    (b / "manifest.json").write_text(json.dumps(board.seal_manifest(man)))
    out = bundle["root"] / "sub.csv"
    code, _, err = run_board(capsys, "--bundle", b, "--images", bundle["images"], "--out", out)
    line = board_error(err)
    assert code == 2 and want in line and not out.exists(), line
    record(f"manifest: {case}", code, want, "no CSV")


@pytest.mark.parametrize(
    ("case", "text", "want"),
    [("not JSON", "{oops", "malformed manifest (not JSON)"), ("a list", "[]", "expected a JSON object")],
)
def test_unparseable_manifest_refused(bundle, capsys, record, case, text, want):
    (bundle["dir"] / "manifest.json").write_text(text)
    code, _, err = run_board(capsys, "--bundle", bundle["dir"], "--verify-only")
    assert code == 2 and want in board_error(err)
    record(f"manifest {case}", code, want, "-")


PRE_CASES = [
    ("not JSON", b"{", "malformed pre-processing file"),
    ("width 0", {**PRE, "input_width": 0}, "'input_width' must be an integer"),
    ("width a string", {**PRE, "input_width": "64"}, "'input_width' must be an integer"),
    ("mean of 2", {**PRE, "mean": [0.5, 0.5]}, "'mean' must be three finite numbers"),
    ("std 0", {**PRE, "std": [0.25, 0, 0.25]}, "every 'std' value must be > 0"),
    ("grayscale not bool", {**PRE, "grayscale_to_rgb": "yes"}, "'grayscale_to_rgb' must be true or false"),
]


@pytest.mark.parametrize(("case", "content", "want"), PRE_CASES)
def test_malformed_preprocess_refused(bundle, capsys, record, case, content, want):
    b = bundle["dir"]
    data = content if isinstance(content, bytes) else json.dumps(content).encode()
    (b / "preprocess.json").write_bytes(data)
    _write_manifest(b)
    code, _, err = run_board(capsys, "--bundle", b, "--images", bundle["images"], "--out", bundle["root"] / "s.csv")
    assert code == 2 and want in board_error(err)
    record(f"preprocess.json {case} (hashes updated)", code, want, "no CSV")


@pytest.mark.parametrize(
    ("case", "data", "want"),
    [
        ("garbage bytes", b"\x00garbage" * 10, "onnxruntime cannot load the model"),
        ("NaN weights", None, "non-finite or malformed pose"),
        ("flipped byte", "flip", "sha256 does not match"),
    ],
)
def test_bad_model_refused(bundle, capsys, record, case, data, want):
    b = bundle["dir"]
    if data == "flip":
        raw = bytearray((b / "model.onnx").read_bytes())
        raw[len(raw) // 2] ^= 1
        (b / "model.onnx").write_bytes(bytes(raw))
    else:
        (b / "model.onnx").write_bytes(data if data is not None else _tiny_model(nan=True))
        _write_manifest(b)
    out = bundle["root"] / "s.csv"
    code, _, err = run_board(capsys, "--bundle", b, "--images", bundle["images"], "--out", out)
    assert code == 2 and want in board_error(err) and not out.exists()
    record(f"model: {case}", code, want, "no CSV")


def test_board_out_paths_refused(bundle, capsys, record):
    b, imgs = bundle["dir"], bundle["images"]
    img = imgs / "img1.jpg"
    before = img.read_bytes()
    cases = [
        ("--out names an input image", img, "would overwrite the input"),
        ("--out names the manifest", b / "manifest.json", "would overwrite the input"),
        ("--out is an existing folder", imgs, "is an existing folder"),
        ("--out inside a file", img / "x.csv", "is not a folder"),
    ]
    for case, out, want in cases:
        code, _, err = run_board(capsys, "--bundle", b, "--images", imgs, "--out", out)
        assert code == 2 and want in board_error(err), (case, err)
        record(f"run.py {case}", code, want, "inputs intact")
    code, _, err = run_board(capsys, "--bundle", b, "--images", imgs, "--out", b / "s.csv", "--timing", img)
    assert code == 2 and "would overwrite the input" in board_error(err)
    assert img.read_bytes() == before and not litter(bundle["root"])
    record("run.py --timing names an input image", code, "would overwrite the input", "inputs intact")


@pytest.mark.parametrize(
    ("case", "how", "want"),
    [("truncated JPEG", "truncated", "truncated JPEG"), ("empty image", "empty", "empty image file")],
)
def test_board_bad_images_refused(bundle, capsys, record, case, how, want):
    img = bundle["images"] / "img2.jpg"
    _corrupt_image(img, how)
    out = bundle["root"] / "s.csv"
    code, _, err = run_board(capsys, "--bundle", bundle["dir"], "--images", bundle["images"], "--out", out)
    assert code == 2 and want in board_error(err) and "img2.jpg" in err and not out.exists()
    record(f"run.py on a {case}", code, f"img2.jpg: {want}", "no CSV")


@pytest.mark.parametrize(
    ("case", "args", "want"),
    [
        ("unknown option", ["--frobnicate"], "unrecognized arguments"),
        ("--images missing", ["--out", "x.csv"], "--images and --out are required"),
        ("--threads 0", ["--images", "IMGS", "--out", "x.csv", "--threads", "0"], "must be >= 1"),
        ("image folder missing", ["--images", "/nonexistent", "--out", "x.csv"], "image folder not found"),
        ("key file missing", ["--verify-only", "--trust", "/nonexistent.key"], "key file not found"),
        ("key not a PEM public key", ["--verify-only", "--trust", "SHORTKEY"], "not an Ed25519 public key"),
    ],
)
def test_board_bad_options(bundle, capsys, record, tmp_path, case, args, want):
    short = tmp_path / "short.key"
    short.write_text("abc")
    args = [str(bundle["images"]) if a == "IMGS" else str(short) if a == "SHORTKEY" else a for a in args]
    code, _, err = run_board(capsys, "--bundle", bundle["dir"], *args)
    assert code == 2 and want in board_error(err)
    record(f"run.py {case}", code, want, "-")


@pytest.mark.parametrize(("exc", "code", "msg"), [(KeyboardInterrupt, 130, "interrupted"), ("sigterm", 143, "SIGTERM")])
def test_board_interrupts_leave_nothing(bundle, capsys, record, monkeypatch, exc, code, msg):
    calls = []

    def predict(*a):
        calls.append(1)
        if exc == "sigterm":
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        raise KeyboardInterrupt

    monkeypatch.setattr(board, "_predict", predict)
    out = bundle["root"] / "s.csv"
    got, _, err = run_board(capsys, "--bundle", bundle["dir"], "--images", bundle["images"], "--out", out)
    assert got == code and f"run.py: {'interrupted (SIGTERM)' if code == 143 else 'interrupted'}" in err
    assert not out.exists() and not litter(bundle["root"]) and calls
    record(f"run.py {'SIGTERM' if code == 143 else 'SIGINT'} during inference", code, f"run.py: {msg}", "no CSV")


def test_board_read_only_output(bundle, capsys, record, monkeypatch):
    def deny(*a, **k):
        raise PermissionError(13, "Permission denied", str(bundle["root"] / "ro"))

    monkeypatch.setattr(board.os, "replace", deny)
    out = bundle["root"] / "s.csv"
    code, _, err = run_board(capsys, "--bundle", bundle["dir"], "--images", bundle["images"], "--out", out)
    assert code == 2 and "Permission denied" in board_error(err) and not litter(bundle["root"])
    record("run.py --out in a read-only folder", code, "PATH: Permission denied", "no temp file")


def test_board_key_never_overwritten(tmp_path, capsys, record):
    key = tmp_path / "k"
    key.write_text("precious")
    code, out = cli("keygen", "--out", key)
    assert code == 2 and "never overwritten" in one_error_line(out) and key.read_text() == "precious"
    assert not (tmp_path / "k.pub").exists()
    record("murso-edge keygen --out over an existing file", code, "exists; a key file is never overwritten", "intact")


# ----------------------------------------------------------------------------------------------- whole pipeline


def test_quantize_output_over_model_folder_refused(tiny_checkpoint, tmp_path, record):
    models = tmp_path / "models"
    models.mkdir()
    import shutil

    shutil.copy(tiny_checkpoint, models / "tiny.pt")
    (models / "tiny.card.json").write_text("{}")
    cal = tmp_path / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 4}))
    rec = tmp_path / "r.yaml"
    rec.write_text(
        yaml.safe_dump(
            {
                "model": {"path": str(models / "tiny.pt")},
                "eval": {"n": 4},
                "calibration": str(cal),
                "output": str(models),
            }
        )
    )
    before = tree(models)
    code, out = cli("quantize", "--recipe", rec)
    line = one_error_line(out)
    assert code == 2 and str(models) in line and tree(models) == before and not litter(tmp_path)
    record("quantize with output: models", code, line.removeprefix("murso-edge: error: ")[:100], "models intact")


# ----------------------------------------------------------------------------------------------- issue 23: file outputs

ROOT = Path(__file__).resolve().parents[1]
BUDGET = ["--budget", str(ROOT / "recipes" / "budgets" / "default.yaml")]
LOOSE = ["--set", "defaults.esa_rel_max=100", "--set", "defaults.esa_abs_max=100"]


def snapshot(*paths: Path) -> dict[str, str | None]:
    """Bytes of every file under ``paths`` (links not followed at the top: a replaced link shows as a change)."""
    out: dict[str, str | None] = {}
    for p in paths:
        if p.is_symlink():
            out[str(p)] = "link -> " + os.readlink(p)
        elif p.is_dir():
            out.update({f"{p}/{k}": v for k, v in tree(p).items()})
        else:
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest() if p.exists() else None
    return out


def refused(args: list, protect: list[Path], *wants: str) -> str:
    """Run a command that must be refused: exit 2, one line holding every ``want``, ``protect`` unchanged."""
    before = snapshot(*protect)
    code, out = cli(*args)
    line = one_error_line(out)
    assert code == 2, out
    for want in wants:
        assert want in line, line
    assert snapshot(*protect) == before
    return line.removeprefix("murso-edge: error: ")


@pytest.fixture()
def work(tmp_path, tiny_checkpoint, speed_src, monkeypatch):
    """A working folder with a model, a SPEED folder and a user's docs/, as the cwd (paths in messages are short)."""
    import shutil

    monkeypatch.chdir(tmp_path)
    shutil.copy(tiny_checkpoint, "m.pt")
    shutil.copytree(speed_src, "DATA", symlinks=True)
    Path("docs").mkdir()
    Path("docs/gate.md").write_text("# how we gate\n")
    return tmp_path


def _short(line: str, root: Path) -> str:
    return line.replace(f"{root}/", "").replace(str(root), ".")


def test_release_card_md_over_the_model_refused(work, record):
    line = refused(
        ["release", "--checkpoint", "m.pt", "--out", "m2.pt", "--card-md", "m2.pt", "--n", "2"],
        [Path("m.pt")],
        "m2.pt: --card-md and --out name the same file",
    )
    assert not Path("m2.pt").exists() and sorted(os.listdir(".")) == ["DATA", "docs", "m.pt"]
    record("release --out m2.pt --card-md m2.pt", 2, line, "nothing written")


@pytest.mark.parametrize(
    ("case", "args", "want"),
    [
        ("--card-md names the card beside --out", ["--out", "m2.pt", "--card-md", "m2.card.json"], "--card-md"),
        ("--curve names the checkpoint", ["--out", "m2.pt", "--curve", "m.pt"], "--curve would replace the input"),
        ("--curve is --card-md", ["--out", "m2.pt", "--curve", "c", "--card-md", "c"], "--card-md and --curve"),
        ("--out through a symlink to the checkpoint", ["--out", "alias.pt"], "the same file under another name"),
        ("--out a hard link of the checkpoint", ["--out", "hard.pt"], "a hard link to it"),
    ],
)
def test_release_outputs_clash_refused(work, record, case, args, want):
    Path("alias.pt").symlink_to("m.pt")
    os.link("m.pt", "hard.pt")
    line = refused(["release", "--checkpoint", "m.pt", *args, "--n", "2"], [Path("m.pt"), Path("alias.pt")], want)
    assert not any(Path(p).exists() for p in ("m2.pt", "m2.card.json", "c"))
    record(f"release {case}", 2, line, "checkpoint intact, nothing written")


@pytest.mark.parametrize(
    ("case", "args", "protect", "want"),
    [
        ("--json a symlink to the labels", ["--json", "DATA/lnk.json"], "DATA", "a file inside the input folder DATA"),
        ("--json the labels through ..", ["--json", "docs/../DATA/train.json"], "DATA", "inside the input folder"),
        ("--json and --submission one file", ["--json", "x.out", "--submission", "x.out"], "m.pt", "name the same"),
        ("--json a hard link of the model", ["--json", "hard.pt"], "m.pt", "--json would replace the input m.pt"),
        ("--submission the model through ..", ["--submission", "docs/../m.pt"], "m.pt", "--submission would replace"),
        ("--json the running program", ["--json", "PROG"], "PROG", "a file inside the input folder"),
    ],
)
def test_evaluate_outputs_clash_refused(work, record, case, args, protect, want):
    import murso_edge

    Path("DATA/lnk.json").symlink_to("train.json")
    os.link("m.pt", "hard.pt")
    prog = Path(murso_edge.__file__).parent / "metrics" / "esa.py"
    args = [str(prog) if a == "PROG" else a for a in args]
    keep = prog if protect == "PROG" else Path(protect)
    line = refused(["evaluate", "--model", "m.pt", "--data", "DATA", "--split", "train", *args], [keep], want)
    assert not Path("x.out").exists() and Path("DATA/lnk.json").is_symlink()
    line = _short(line, work).replace(str(prog.parents[1]), "<murso_edge>")
    record(f"evaluate {case}", 2, line, "inputs intact, nothing written")


def test_calib_list_over_its_labels_refused(work, record):
    line = refused(
        ["calib-list", "--data", "DATA", "--n", "2", "--out", "DATA/train.json"],
        [Path("DATA")],
        "DATA/train.json: --out would replace a file inside the input folder DATA",
    )
    code, out = cli("calib-list", "--data", "DATA", "--n", "2", "--out", "DATA/cal.yaml")  # a new file there is fine
    assert code == 0 and Path("DATA/cal.yaml").is_file(), out
    record("calib-list --out DATA/train.json (the labels it reads)", 2, line, "labels intact")


@pytest.mark.parametrize(
    ("case", "args", "want"),
    [
        (
            "score --json the labels",
            ["score", "--submission", "sub.csv", "--labels", "DATA/train.json", "--json", "DATA/train.json"],
            "--json would replace the input DATA/train.json",
        ),
        (
            "score --json the submission",
            ["score", "--submission", "sub.csv", "--labels", "DATA/train.json", "--json", "sub.csv"],
            "--json would replace the input sub.csv",
        ),
        ("fit-table --json its --target YAML", ["fit-table", "--target", "t.yaml", "--json", "t.yaml"], "t.yaml"),
        ("samples --out a YAML file", ["samples", "--out", "t.yaml", "--rows", "1", "--cols", "1"], "expected a .png"),
        ("synth --out its --scene file", ["synth", "--out", "t.yaml", "--n", "1", "--scene", "t.yaml"], "t.yaml"),
        ("train whose init model is its out_dir's model.pt", ["train", "--recipe", "run/r.yaml"], "run/model.pt"),
    ],
)
def test_other_commands_outputs_clash_refused(work, record, case, args, want):
    import shutil

    labels = json.loads(Path("DATA/train.json").read_text())
    Path("sub.csv").write_text(
        "".join(",".join(map(str, [e["filename"], *e["q_vbs2tango"], *e["r_Vo2To_vbs_true"]])) + "\n" for e in labels)
    )
    shutil.copy(ROOT / "recipes" / "targets" / "zu3eg.yaml", "t.yaml")
    Path("run").mkdir()
    Path("run/model.pt").write_bytes(Path("m.pt").read_bytes())
    Path("run/r.yaml").write_text(yaml.safe_dump({"out_dir": "run", "init": {"from_model": "run/model.pt"}}))
    line = refused(args, [Path("sub.csv"), Path("t.yaml"), Path("DATA"), Path("run")], want)
    record(case, 2, _short(line, work), "inputs intact")


def test_atomic_write_refuses_noted_inputs(tmp_path, record):
    """The write itself checks (not only the CLI options): an input noted while reading is protected too."""
    from murso_edge.io import input_scope, note_input

    data = tmp_path / "data"
    data.mkdir()
    (data / "train.json").write_text("labels")
    os.link(data / "train.json", tmp_path / "hard.json")
    (tmp_path / "link.json").symlink_to(data / "train.json")
    with input_scope():
        note_input(data)
        for target in (data / "train.json", tmp_path / "link.json", data / "sub" / ".." / "train.json"):
            with pytest.raises(UserError, match="would replace"), atomic_write(target) as f:
                f.write("x")
        note_input(data / "train.json")
        with pytest.raises(UserError, match="a hard link to it"), atomic_write(tmp_path / "hard.json") as f:
            f.write("x")
        with atomic_write(data / "metrics.json") as f:  # a new file beside the data is allowed
            f.write("{}")
    assert (data / "train.json").read_text() == "labels" and (tmp_path / "link.json").is_symlink()
    assert sorted(os.listdir(data)) == ["metrics.json", "train.json"]
    record("a write (not an option) onto a noted input: link, .., hard link", 2, "would replace ...", "input intact")


def test_gate_out_dir_over_a_user_folder_refused(work, tiny_int8, record):
    line = refused(
        ["gate", "--report", tiny_int8["out"] / "report.json", "--target", "zu3eg", "--out-dir", "docs", *BUDGET],
        [Path("docs")],
        "docs: folder holds files murso-edge did not write (e.g. gate.md)",
    )
    assert sorted(os.listdir(".")) == ["DATA", "docs", "m.pt"]
    record("gate --out-dir docs (holds the user's gate.md)", 2, line, "docs intact")


def test_gate_out_dir_into_a_quantize_output_refused(work, tiny_int8, record):
    out = tiny_int8["out"]
    line = refused(
        ["gate", "--report", out / "report.json", "--target", "zu3eg", "--out-dir", out, *BUDGET],
        [out],
        "the output contains the input",
    )
    record("gate --out-dir the quantize output itself", 2, _short(line, out.parent), "output intact")


def test_gate_output_nested_in_a_quantize_output_keeps_it_replaceable(tmp_path, record):
    """The gate's default folder lies inside the quantize output: it is published as an output of its own, and the
    next quantize run over that output still works (it used to be refused: "holds junit.xml")."""
    out = tmp_path / "int8"
    publish(out, "v1", kind="quantize")
    with staged_dir(out / "gate-zu3eg", inputs=[out / "report.json"], kind="gate") as stage:
        for name in ("gate.json", "gate.md", "junit.xml"):
            (stage / name).write_text("{}")
    assert (out / "gate-zu3eg" / "gate.json").is_file()
    publish(out, "v2", kind="quantize")
    assert tag_of(out) == "v2" and not litter(tmp_path)
    record("gate output nested in a quantize output, then quantize again", 0, "-", "new output complete")


def test_gate_summary_clashes_and_failures(work, tiny_int8, record, monkeypatch):
    import shutil

    shutil.copytree(tiny_int8["out"], "rep", symlinks=False)
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", "rep/report.json")
    line = refused(
        ["gate", "--report", "rep/report.json", "--target", "zu3eg", "--out-dir", "g", *BUDGET, *LOOSE],
        [Path("rep")],
        "GITHUB_STEP_SUMMARY would replace the input rep/report.json",
    )
    assert not Path("g").exists()
    record("gate with GITHUB_STEP_SUMMARY naming its report", 2, line, "report intact, nothing written")
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", "g/gate.md")
    line = refused(
        ["gate", "--report", "rep/report.json", "--target", "zu3eg", "--out-dir", "g", *BUDGET], [], "overlap"
    )
    record("gate with GITHUB_STEP_SUMMARY inside its --out-dir", 2, line, "nothing written")
    Path("ro").mkdir()
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", "ro")  # a folder: cannot be appended to
    code, out = cli("gate", "--report", "rep/report.json", "--target", "zu3eg", "--out-dir", "g", *BUDGET, *LOOSE)
    warn = one_error_line(out, "murso-edge: warning:")
    assert code == 0 and "GITHUB_STEP_SUMMARY: could not append" in warn and "Traceback" not in out
    assert json.loads(Path("g/gate.json").read_text())["passed"]
    record("gate with a GITHUB_STEP_SUMMARY that cannot be written", code, warn, "gate outputs written; its exit code")


@pytest.mark.parametrize(
    ("sig", "code", "msg"), [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "SIGTERM")]
)
def test_gate_signals_one_line(work, tiny_int8, record, monkeypatch, sig, code, msg):
    import murso_edge.budget.gate as gate_mod

    def interrupted(*_a, **_k):
        os.kill(os.getpid(), sig)
        time.sleep(5)

    monkeypatch.setattr(gate_mod, "evaluate_gate", interrupted)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        r = runner.invoke(
            app,
            ["gate", "--report", str(tiny_int8["out"] / "report.json"), "--target", "zu3eg", "--out-dir", "g", *BUDGET],
        )
    finally:
        signal.signal(signal.SIGINT, previous)
    assert r.exit_code == code and msg in r.output and "Traceback" not in r.output and not Path("g").exists()
    line = "murso-edge: interrupted" + (" (SIGTERM)" if code == 143 else "")
    assert line in r.output
    record(f"{sig.name} during gate", code, line, "nothing written")


# ----------------------------------------------------------------------------------------------- issue 23: nesting


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


@pytest.mark.parametrize(
    ("case", "text"),
    [
        ("5000 levels of lists", "a: " + _nested(5000) + "\n"),
        ("65 levels of mappings", "".join("  " * i + f"k{i}:\n" for i in range(65)) + "  " * 65 + "v: 1\n"),
        ("an alias that refers to itself", "a: &x [1, *x]\n"),
    ],
)
def test_nested_yaml_recipe_refused(tmp_path, record, case, text):
    p = tmp_path / "deep.yaml"
    p.write_text(text)
    line = refused(["quantize", "--recipe", p], [p], f"{p}: nested deeper than 64 levels")
    record(f"recipe YAML: {case}", 2, line.replace(str(tmp_path) + "/", ""), "-")


def test_alias_bomb_is_checked_quickly():
    """9 levels of 9-fold aliases (387 million leaves if expanded): the depth walk visits each node once."""
    from murso_edge.config import check_nesting

    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 10)]
    data = yaml.safe_load("\n".join(lines))
    t0 = time.perf_counter()
    check_nesting(data, "bomb.yaml")
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("command", ["export", "gate"])
def test_nested_report_refused(tmp_path, record, command):
    rep = tmp_path / "int8" / "report.json"
    rep.parent.mkdir()
    rep.write_text('{"files": ' + _nested(100_000) + "}")
    extra = ["--out", tmp_path / "b"] if command == "export" else ["--target", "zu3eg", "--out-dir", tmp_path / "g"]
    line = refused([command, "--report", rep, *extra, *(BUDGET if command == "gate" else [])], [rep], str(rep))
    assert not (tmp_path / "b").exists() and not (tmp_path / "g").exists()
    record(f"{command} --report nested 100,000 levels", 2, line.replace(str(tmp_path) + "/", ""), "nothing written")


# ----------------------------------------------------------------------------------------------- issue 23: copies


def _copy(tool: str, src: Path, dest: Path) -> Path:
    """Copy the output folder ``src`` into ``dest`` with ``tool`` as an operator would; returns the copy."""
    import shutil

    dest.mkdir()
    if tool == "rsync -a" and shutil.which("rsync") is None:
        pytest.skip("rsync is not installed")
    cmd = {
        "cp -r": ["cp", "-r", str(src), str(dest)],
        "rsync -a": ["rsync", "-a", str(src), f"{dest}/"],
        "tar": ["sh", "-c", f"tar cf - -C '{src.parent}' '{src.name}' | tar xf - -C '{dest}'"],
    }[tool]
    subprocess.run(cmd, check=True, capture_output=True)
    copy = dest / src.name
    assert copy.is_dir() and not copy.is_symlink()
    return copy


@pytest.mark.parametrize("tool", ["cp -r", "rsync -a", "tar"])
def test_copy_of_a_quantize_output_is_complete(tiny_int8, tmp_path, record, tool):
    out = tiny_int8["out"]
    assert out.is_dir() and not out.is_symlink()
    copy = _copy(tool, out, tmp_path / "card")
    rep = json.loads((copy / "report.json").read_text())
    assert rep["files"]
    for name, f in rep["files"].items():
        assert hashlib.sha256((copy / name).read_bytes()).hexdigest() == f["sha256"], name
    record(f"{tool} of a quantize output", 0, "-", f"all {len(rep['files'])} files, sha256 as in report.json")


@pytest.fixture(scope="module")
def exported(tmp_path_factory, tiny_int8):
    d = tmp_path_factory.mktemp("exported")
    code, out = cli("export", "--recipe", tiny_int8["recipe"], "--out", d / "bundle")
    assert code == 0, out
    return d / "bundle"


@pytest.mark.parametrize("tool", ["cp -r", "rsync -a", "tar"])
def test_copy_of_a_bundle_verifies(exported, tmp_path, record, tool):
    copy = _copy(tool, exported, tmp_path / "card")
    assert sorted(os.listdir(copy)) == sorted(os.listdir(exported))
    p = subprocess.run([sys.executable, str(copy / "run.py"), "--verify-only"], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    record(f"{tool} of an export bundle, then run.py --verify-only on the copy", 0, "-", "verified")


def test_gate_fails_closed_on_a_bug(work, tiny_int8, record, monkeypatch):
    """Other commands keep a bug's traceback (exit 1); the gate's exit 1 means "exceeded", so a bug is exit 2."""
    import murso_edge.budget.gate as gate_mod

    def broken(*_a, **_k):
        raise ZeroDivisionError("a bug in a check")

    monkeypatch.setattr(gate_mod, "evaluate_gate", broken)
    line = refused(
        ["gate", "--report", tiny_int8["out"] / "report.json", "--target", "zu3eg", "--out-dir", "g", *BUDGET],
        [tiny_int8["out"]],
        "gate could not evaluate: ZeroDivisionError: a bug in a check",
    )
    assert not Path("g").exists()
    record("gate hits a bug (an unexpected exception)", 2, line, "nothing written")
