"""``murso-edge quantize`` end to end on a tiny model: report keys, reproducible artifact, clean failures."""

import hashlib
import json

import pytest
import yaml
from typer.testing import CliRunner

from murso_edge.cli.main import app

runner = CliRunner()


@pytest.fixture()
def recipe(tiny_checkpoint, tmp_path):
    cal = tmp_path / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    r = {
        "name": "tiny-int8",
        "model": {"path": str(tiny_checkpoint), "bins": 4},
        "eval": {"data": "synthetic", "split": "test", "n": 8, "batch_size": 8},
        "calibration": str(cal),
        "quantize": {"calibration": {"method": "minmax", "batch_size": 4}},
        "latency": {"runs": 30, "warmup": 1},
        "output": str(tmp_path / "out" / "int8"),
    }
    path = tmp_path / "int8.yaml"
    path.write_text(yaml.safe_dump(r))
    return path


def _quantize(recipe, *sets):
    args = ["quantize", "--recipe", str(recipe)]
    for s in sets:
        args += ["--set", s]
    return runner.invoke(app, args)


def test_quantize_writes_measured_report(recipe, tmp_path):
    r = _quantize(recipe)
    assert r.exit_code == 0, r.output
    out = tmp_path / "out" / "int8"
    assert sorted(p.name for p in out.iterdir()) == ["model_fp32.onnx", "model_int8.onnx", "report.json", "report.md"]
    rep = json.loads((out / "report.json").read_text())
    for part in ("float", "int8"):
        assert set(rep[part]) >= {"esa", "e_q_deg", "e_t_rel", "e_t_m", "n_images"}
        assert rep[part]["n_images"] == 8
    f, i = rep["float"]["esa"], rep["int8"]["esa"]
    assert rep["degradation"]["esa_rel"] == pytest.approx((i - f) / f)
    # the fp32 ONNX artifact scores like the torch float model (same decoding, same images)
    assert rep["float_onnx"]["esa"] == pytest.approx(f, rel=1e-4)
    sha = hashlib.sha256((out / "model_int8.onnx").read_bytes()).hexdigest()
    assert rep["files"]["model_int8.onnx"]["sha256"] == sha
    assert rep["files"]["model_int8.onnx"]["bytes"] < 0.45 * rep["files"]["model_fp32.onnx"]["bytes"]
    assert rep["params"]["bytes_int8"] < rep["params"]["bytes_fp32"] / 3
    assert rep["latency_ms"]["threads"] == 1 and rep["latency_ms"]["int8_ort"] > 0
    assert "ESA degradation" in (out / "report.md").read_text()


def test_same_recipe_same_seed_same_bytes(recipe, tmp_path):
    assert _quantize(recipe).exit_code == 0
    a = (tmp_path / "out" / "int8" / "model_int8.onnx").read_bytes()
    assert _quantize(recipe, f"output={tmp_path / 'again'}").exit_code == 0
    b = (tmp_path / "again" / "model_int8.onnx").read_bytes()
    assert hashlib.sha256(a).hexdigest() == hashlib.sha256(b).hexdigest()


def test_options_cle_bias_correction_entropy_keep_float(recipe, tmp_path):
    r = _quantize(
        recipe,
        "quantize.equalize.enabled=true",
        "quantize.bias_correction=true",
        "quantize.calibration.method=entropy",
        "quantize.keep_float=['ori.*']",
    )
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "out" / "int8" / "report.json").read_text())
    assert rep["steps"]["equalize"] and rep["steps"]["bias_correction"]
    assert rep["steps"]["depthwise_range_spread_equalized"] < rep["steps"]["depthwise_range_spread_folded"]
    assert len(rep["steps"]["keep_float_nodes"]) == 1 and "float_prepared" in rep


def _one_line_exit_2(r):
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("murso-edge: error:"), r.output
    return lines[0]


def test_bad_inputs_fail_cleanly_without_output(recipe, tmp_path):
    data = yaml.safe_load(recipe.read_text())
    out = tmp_path / "out"

    typo = dict(data, quantise={"x": 1})
    (tmp_path / "typo.yaml").write_text(yaml.safe_dump(typo))
    msg = _one_line_exit_2(runner.invoke(app, ["quantize", "--recipe", str(tmp_path / "typo.yaml")]))
    assert "typo.yaml" in msg and "quantise" in msg and "unknown key" in msg

    msg = _one_line_exit_2(_quantize(recipe, "quantize.calibration.method=kl"))
    assert "quantize.calibration.method" in msg

    msg = _one_line_exit_2(_quantize(recipe, f"model.path={tmp_path / 'nope.pt'}"))
    assert "nope.pt" in msg

    (tmp_path / "junk.pt").write_bytes(b"\x00garbage")
    msg = _one_line_exit_2(_quantize(recipe, f"model.path={tmp_path / 'junk.pt'}"))
    assert "not a readable PyTorch checkpoint" in msg

    (tmp_path / "empty.yaml").write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 0}))
    msg = _one_line_exit_2(_quantize(recipe, f"calibration={tmp_path / 'empty.yaml'}"))
    assert "empty" in msg

    msg = _one_line_exit_2(_quantize(recipe, "model.bins=8"))
    assert "bins=4" in msg and "bins=8" in msg

    msg = _one_line_exit_2(runner.invoke(app, ["quantize", "--recipe", str(tmp_path / "missing.yaml")]))
    assert "missing.yaml" in msg
    assert not out.exists() or not any(out.iterdir())
