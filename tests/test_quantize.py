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


@pytest.mark.slow
def test_quantize_writes_measured_report(recipe, tmp_path):
    r = _quantize(recipe)
    assert r.exit_code == 0, r.output
    out = tmp_path / "out" / "int8"
    visible = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert visible == ["model_fp32.onnx", "model_int8.onnx", "report.json", "report.md"]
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
    assert "degradation" in (out / "report.md").read_text()


@pytest.mark.slow
def test_same_recipe_same_seed_same_bytes(recipe, tmp_path):
    assert _quantize(recipe).exit_code == 0
    a = (tmp_path / "out" / "int8" / "model_int8.onnx").read_bytes()
    assert _quantize(recipe, f"output={tmp_path / 'again'}").exit_code == 0
    b = (tmp_path / "again" / "model_int8.onnx").read_bytes()
    assert hashlib.sha256(a).hexdigest() == hashlib.sha256(b).hexdigest()


def _graph(path):
    import onnx

    return onnx.load(str(path)).graph


@pytest.mark.slow
def test_options_cle_bias_correction_entropy_keep_float(recipe, tmp_path):
    """Each v1 option changes the artifact the way it claims: CLE turns ReLU6 (Clip) into Relu, keep_float leaves
    the orientation Gemm's weight in float, a clipping calibration (percentile) changes activation ranges."""
    import numpy as np
    from onnx import numpy_helper

    assert _quantize(recipe).exit_code == 0
    base = tmp_path / "out" / "int8" / "model_int8.onnx"
    base_copy = tmp_path / "base_int8.onnx"
    base_copy.write_bytes(base.read_bytes())
    base_fp32 = tmp_path / "base_fp32.onnx"
    base_fp32.write_bytes((base.parent / "model_fp32.onnx").read_bytes())
    r = _quantize(
        recipe,
        "quantize.equalize.enabled=true",
        "quantize.bias_correction=true",
        "quantize.keep_float=['ori.*']",
        f"output={tmp_path / 'opts'}",
    )
    assert r.exit_code == 0, r.output
    g0, g1 = _graph(base_copy), _graph(tmp_path / "opts" / "model_int8.onnx")
    # CLE: ReLU6 (Clip) -> ReLU in the float model the int8 one is quantized from (the quantizer then folds both
    # activations into the output ranges, so the fp32 candidate is where it shows)
    f0, f1 = _graph(base_fp32), _graph(tmp_path / "opts" / "model_fp32.onnx")
    ops0, ops1 = [n.op_type for n in f0.node], [n.op_type for n in f1.node]
    assert "Relu" not in ops0 and ops1.count("Relu") >= 30
    assert ops1.count("Relu") + ops1.count("Clip") == ops0.count("Clip")  # every ReLU6 of a CLE pair became a ReLU
    gemm = {n.name: n for n in g1.node if n.op_type == "Gemm"}
    inits = {i.name: i for i in g1.initializer}
    producers = {o: n for n in g1.node for o in n.output}
    ori = next(n for name, n in gemm.items() if "ori" in name)
    assert ori.input[1] in inits and inits[ori.input[1]].data_type == 1  # float weight feeds the Gemm directly
    pos = next(n for name, n in gemm.items() if "pos" in name)
    assert producers[pos.input[1]].op_type == "DequantizeLinear"  # the position head stays int8
    rep = json.loads((tmp_path / "opts" / "report.json").read_text())
    assert [s["kind"] for s in rep["stages"]] == ["fold_bn", "equalize", "bias_correction", "ptq"]
    assert rep["stages"][1]["details"]["depthwise_range_spread"] < rep["stages"][0]["details"]["depthwise_range_spread"]

    r = _quantize(
        recipe,
        "quantize.calibration.method=percentile",
        "quantize.calibration.percentile=99",
        f"output={tmp_path / 'ent'}",
    )
    assert r.exit_code == 0, r.output

    def act_scales(g):
        ini = {i.name: numpy_helper.to_array(i) for i in g.initializer}
        return sorted(
            float(ini[n.input[1]]) for n in g.node if n.op_type == "QuantizeLinear" and ini[n.input[1]].ndim == 0
        )

    a, b = act_scales(g0), act_scales(_graph(tmp_path / "ent" / "model_int8.onnx"))
    assert len(a) == len(b) and not np.allclose(a, b)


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
