"""The CLI: commands run end to end, user mistakes give one line and exit 2 (never a traceback)."""

import json

import pytest
import torch
from typer.testing import CliRunner

from murso_edge.cli.main import app

runner = CliRunner()


def _run(*args):
    return runner.invoke(app, list(args))


CLI_COMMANDS = {
    "model-info", "evaluate", "synth", "samples", "train", "quantize", "compress", "calib-list", "inspect", "gate",
    "fit-table", "export", "score", "release",
}  # fmt: skip


def test_help_lists_stages():
    """``--help`` lists every command (the compression, gate and export ones too) in its command table, and those
    three are wired: called without their input each answers a usage error naming it, exit 2, no traceback."""
    import re

    r = _run("--help")
    assert r.exit_code == 0
    listed = set(re.findall(r"^\W ([a-z][a-z0-9-]*)  ", r.output, re.M))  # a row of the Commands box
    assert listed >= CLI_COMMANDS, sorted(CLI_COMMANDS - listed)
    for cmd, missing in (("quantize", "'--recipe'"), ("gate", "'--report'"), ("export", "--recipe or --report")):
        r = _run(cmd)
        assert r.exit_code == 2 and missing in r.output and "Traceback" not in r.output, (cmd, r.output)


def test_model_info_prints_paper_counts():
    r = _run("model-info")
    assert r.exit_code == 0
    assert "2,883,587" in r.output and "44,203,523" in r.output and "204" in r.output


def test_evaluate_writes_json_with_keys(tiny_checkpoint, tmp_path):
    out = tmp_path / "m.json"
    r = _run(
        "evaluate",
        "--model",
        str(tiny_checkpoint),
        "--data",
        "synthetic",
        "--split",
        "test",
        "--n",
        "8",
        "--json",
        str(out),
    )
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    for k in ("esa", "e_q_deg", "e_t_rel", "e_t_m", "n_images", "by_distance"):
        assert k in d
    assert d["n_images"] == 8
    assert abs(d["esa"] - (d["e_q_rad"] + d["e_t_rel"])) < 1e-9


def test_evaluate_on_speed_folder_matches_synthetic(tiny_checkpoint, tmp_path):
    """The same images scored through the SPEED reader (JPEG on disk) and rendered in memory agree closely."""
    r = _run("synth", "--out", str(tmp_path / "speed"), "--n", "4", "--seed", "3", "--size", "64x40")
    assert r.exit_code == 0, r.output
    r = _run(
        "evaluate",
        "--model",
        str(tiny_checkpoint),
        "--data",
        str(tmp_path / "speed"),
        "--split",
        "train",
        "--json",
        str(tmp_path / "a.json"),
        "--submission",
        str(tmp_path / "sub.csv"),
    )
    assert r.exit_code == 0, r.output
    disk = json.loads((tmp_path / "a.json").read_text())
    r = _run(
        "evaluate",
        "--model",
        str(tiny_checkpoint),
        "--data",
        "synthetic",
        "--split",
        "test",
        "--n",
        "4",
        "--json",
        str(tmp_path / "b.json"),
    )
    assert r.exit_code == 0, r.output
    mem = json.loads((tmp_path / "b.json").read_text())
    assert disk["n_images"] == mem["n_images"] == 4
    # same labels (the SPEED reader returns what synth wrote) and nearly the same images (JPEG round trip): the
    # position error depends on labels and predictions only, so it must agree closely
    assert disk["e_t_m"] == pytest.approx(mem["e_t_m"], rel=0.02)
    assert disk["esa"] == pytest.approx(mem["esa"], rel=0.05)
    assert len((tmp_path / "sub.csv").read_text().splitlines()) == 4


def test_user_errors_exit_2_with_one_line(tiny_checkpoint, tmp_path):
    cases = [
        ("evaluate", "--model", str(tmp_path / "missing.pt")),
        ("evaluate", "--model", str(tiny_checkpoint), "--split", "nope"),
        ("evaluate", "--model", str(tiny_checkpoint), "--bins", "8"),
        ("evaluate", "--model", str(tiny_checkpoint), "--data", str(tmp_path / "no-such-root")),
    ]
    (tmp_path / "junk.pt").write_bytes(b"this is not a checkpoint")
    cases.append(("evaluate", "--model", str(tmp_path / "junk.pt")))
    for args in cases:
        r = _run(*args)
        assert r.exit_code == 2, (args, r.output)
        assert "Traceback" not in r.output
        err = [ln for ln in r.output.splitlines() if ln.strip()]
        assert len(err) == 1 and err[0].startswith("murso-edge: error:"), (args, r.output)


def test_wrong_bins_weights_rejected(tmp_path):
    import pytest

    from murso_edge.errors import UserError
    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import CheckpointMeta, ModelConfig, load_checkpoint

    m = MobileURSONet(bins=4)
    ck = {
        "format": "murso-edge-checkpoint",
        "format_version": 1,
        "meta": CheckpointMeta(model=ModelConfig(bins=8)).to_dict(),
        "state_dict": m.state_dict(),
    }
    torch.save(ck, tmp_path / "bad.pt")
    with pytest.raises(UserError, match=r"do not fit the declared model \(bins=8\).*ori.1.weight"):
        load_checkpoint(tmp_path / "bad.pt")


def test_evaluate_seed_scores_other_images_and_is_refused_off_synthetic(tiny_checkpoint, tmp_path):
    def esa(*extra):
        out = tmp_path / f"m{len(extra)}.json"
        r = _run("evaluate", "--model", str(tiny_checkpoint), "--n", "4", "--json", str(out), *extra)
        assert r.exit_code == 0, r.output
        return json.loads(out.read_text())

    plain, seeded, own = esa(), esa("--seed", "11"), esa("--seed", "3", "--split", "test")
    assert seeded["seed"] == 11 and seeded["esa"] != plain["esa"]
    assert own["esa"] == plain["esa"]  # seed 3 is the test split's own seed
    r = _run("evaluate", "--model", str(tiny_checkpoint), "--data", str(tmp_path), "--seed", "11")
    assert r.exit_code == 2 and "--seed 11" in r.output


def test_every_command_goes_through_the_one_error_path():
    """Each sub-command is wrapped by cli.common.user_errors (functools.wraps leaves ``__wrapped__``), so a user
    error, an OS error on a user's path and SIGINT/SIGTERM end the same way in every command (issue 23: the gate
    was not)."""
    from murso_edge.cli.main import app

    names = {c.name or c.callback.__name__: c.callback for c in app.registered_commands}
    assert {"gate", "evaluate", "quantize", "export", "release", "calib-list", "score", "train"} <= set(names)
    unwrapped = sorted(n for n, cb in names.items() if not hasattr(cb, "__wrapped__"))
    assert unwrapped == []
