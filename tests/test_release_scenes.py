"""`murso-edge release --scenes`: the card carries in-domain and shifted figures that `evaluate --scene` reproduces."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from murso_edge.cli.main import app


def test_release_card_scene_figures_match_evaluate_and_g_is_their_ratio(tmp_path, tiny_checkpoint):
    out = tmp_path / "m.pt"
    r = CliRunner().invoke(
        app,
        [
            "release",
            "--checkpoint",
            str(tiny_checkpoint),
            "--out",
            str(out),
            "--n",
            "4",
            "--scenes",
            "v1,shift-dark",
            "--n-scene",
            "6",
        ],
    )
    assert r.exit_code == 0, r.output
    card = json.loads(out.with_suffix(".card.json").read_text())
    sc = card["scenes"]
    for name in ("v1", "shift-dark"):
        ev = tmp_path / f"{name}.json"
        r = CliRunner().invoke(app, ["evaluate", "--model", str(out), "--scene", name, "--n", "6", "--json", str(ev)])
        assert r.exit_code == 0, r.output
        want = json.loads(ev.read_text())
        assert sc[name]["n_images"] == 6
        assert abs(sc[name]["esa"] - want["esa"]) < 1e-9
        assert abs(sc[name]["e_q_deg"] - want["e_q_deg"]) < 1e-6
        assert sc[name]["esa_se"] > 0
    s = sc["shift_summary"]
    assert s["sets"] == ["shift-dark"]
    assert abs(s["mean_shift_esa"] - sc["shift-dark"]["esa"]) < 1e-12
    assert abs(s["g_factor_vs_v1"] - sc["shift-dark"]["esa"] / sc["v1"]["esa"]) < 1e-12


def test_release_with_an_unknown_scene_is_one_line_and_writes_nothing(tmp_path, tiny_checkpoint):
    out = tmp_path / "m.pt"
    r = CliRunner().invoke(
        app, ["release", "--checkpoint", str(tiny_checkpoint), "--out", str(out), "--scenes", "v1,no-such-scene"]
    )
    assert r.exit_code == 2
    assert "no-such-scene" in r.output and "Traceback" not in r.output
    assert not out.exists() and not out.with_suffix(".card.json").exists()
