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


def test_card_says_how_a_distilled_mixture_run_was_trained():
    """A card of a learning-without-forgetting run names its warm start, its mixture and its teacher."""
    from murso_edge.train.release import _method_lines

    tr = {
        "init": {"from_model": "models/broad-8bins.pt", "orientation_head": "copy"},
        "scene_mix": {"v1": 0.5},
        "scene_augment": ["v1"],
        "distill": {"from_model": "models/reference-8bins.pt", "scene": "v1"},
    }
    text = "\n".join(_method_lines(tr))
    assert "models/broad-8bins.pt" in text and "v1 50 %" in text and "own augmentation for v1" in text
    assert "the v1 images from `models/reference-8bins.pt`" in text
    assert _method_lines({"init": None, "scene_mix": {}, "distill": None}) == []  # a plain run: no extra lines


def _run_folder(tmp_path, tiny_checkpoint, log_text):
    import shutil

    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(tiny_checkpoint, run / "model.pt")  # a finished run's model.pt has no train_state
    (run / "log.json").write_text(log_text)
    return run


def test_release_of_a_finished_run_takes_its_curve_from_log_json(tmp_path, tiny_checkpoint):
    rows = [
        {
            "images_seen": n,
            "epoch": n / 10200,
            "lr": 1e-4,
            "val_esa": esa,
            "val_e_q_deg": 50.0,
            "val_e_q_deg_median": 40.0,
            "val_e_t_rel": 0.05,
        }
        for n, esa in ((1000, 0.9), (2000, 0.7))
    ]
    run = _run_folder(tmp_path, tiny_checkpoint, json.dumps(rows))
    out, curve, md = tmp_path / "m.pt", tmp_path / "curve.png", tmp_path / "card.md"
    args = ["release", "--checkpoint", str(run / "model.pt"), "--out", str(out), "--n", "4"]
    r = CliRunner().invoke(app, [*args, "--curve", str(curve), "--card-md", str(md)])
    assert r.exit_code == 0, r.output
    assert curve.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    card = json.loads(out.with_suffix(".card.json").read_text())
    assert [row["val_esa"] for row in card["learning_curve"]] == [0.9, 0.7]
    assert "![learning curve](curve.png)" in md.read_text()


def test_release_refuses_a_log_json_without_the_plotted_numbers(tmp_path, tiny_checkpoint):
    run = _run_folder(tmp_path, tiny_checkpoint, json.dumps([{"images_seen": "many"}]))
    out = tmp_path / "m.pt"
    r = CliRunner().invoke(app, ["release", "--checkpoint", str(run / "model.pt"), "--out", str(out), "--n", "4"])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "log.json" in lines[0] and "val_esa" in lines[0]
    assert not out.exists()
