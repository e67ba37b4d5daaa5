"""Graph analyser against hand counts, target profiles, and the gate's exit codes and outputs."""

import json

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper
from typer.testing import CliRunner

from murso_edge.budget.graph import analyse, estimate_int8
from murso_edge.budget.targets import available_targets, load_target
from murso_edge.cli.main import app
from murso_edge.compress.fold import fold_batchnorm
from murso_edge.export.onnx_graph import export_onnx
from murso_edge.model import MobileURSONet
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing
from murso_edge.precision import INT8

runner = CliRunner()


def _export(bins, w, h, keep_bn=False):
    m = MobileURSONet(bins=bins).eval()
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=w, input_height=h))
    return export_onnx(m if keep_bn else fold_batchnorm(m), meta, keep_batchnorm=keep_bn)


def test_backbone_parameter_count_from_graph():
    rep = analyse(_export(8, 64, 64, keep_bn=True))
    backbone = sum(x.params for x in rep.layers if x.module.startswith("features"))
    assert backbone == 2_223_872  # MobileNet-v2 width 1.0 to features.18 (reference count)
    assert rep.params == 2_883_587


def test_mobilenet_v2_macs_at_224():
    rep = analyse(_export(8, 224, 224))
    backbone = sum(x.macs for x in rep.layers if x.module.startswith("features"))
    # Sandler et al. 2018 report ~300 M multiply-adds for MobileNet-v2 1.0 at 224x224 (torchvision: 300.8 M,
    # of which 1.28 M is its ImageNet classifier, absent here)
    assert abs(backbone - 299.5e6) / 299.5e6 < 0.005
    ori = next(x for x in rep.layers if x.module == "ori.1")
    assert ori.macs == 1280 * 512 and ori.params == 1281 * 512


def _two_conv_graph():
    """input 1x3x8x8 -> Conv(3->4, 3x3, pad 1) -> Conv(4->2, 1x1) -> output 1x2x8x8, float32."""
    w1 = numpy_helper.from_array(np.ones((4, 3, 3, 3), np.float32), "w1")
    b1 = numpy_helper.from_array(np.zeros(4, np.float32), "b1")
    w2 = numpy_helper.from_array(np.ones((2, 4, 1, 1), np.float32), "w2")
    nodes = [
        helper.make_node("Conv", ["x", "w1", "b1"], ["h"], name="/c1/Conv", pads=[1, 1, 1, 1]),
        helper.make_node("Conv", ["h", "w2"], ["y"], name="/c2/Conv"),
    ]
    g = helper.make_graph(
        nodes,
        "two",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 8, 8])],
        [w1, b1, w2],
    )
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_tiny_graph_by_hand():
    rep = analyse(_two_conv_graph())
    # params: 4*3*3*3 + 4 = 112 and 2*4 = 8; bytes x4
    assert [x.params for x in rep.layers] == [112, 8]
    assert rep.param_bytes == 120 * 4
    # MACs: 4*8*8 outputs * 27 + 2*8*8 outputs * 4
    assert rep.macs == 256 * 27 + 128 * 4
    # peak: during conv1, x (3*64*4 = 768 B) and h (4*64*4 = 1024 B) are alive: 1792 B;
    # during conv2, h (1024) and y (2*64*4 = 512): 1536 B
    assert rep.peak_activation_bytes == 1792


def test_qdq_artifact_bytes_and_int8_estimate(tiny_int8):
    """The real QDQ artifact and the float-graph estimate agree on parameter bytes."""
    q = analyse(tiny_int8["out"] / "model_int8.onnx")
    f = analyse(tiny_int8["out"] / "model_fp32.onnx")
    assert q.quantized and not f.quantized
    assert q.params == f.params and q.macs == f.macs
    assert f.param_bytes == 4 * f.params
    assert estimate_int8(f)[0] == q.param_bytes
    assert all(x.precision == "int8" for x in q.layers)
    assert q.peak_activation_bytes * 4 == f.peak_activation_bytes  # uint8 activations vs float32


def test_target_profiles_load_and_estimate():
    assert {"zynq-7020", "zynq-7030", "zu3eg", "zu7ev", "zu9eg"} <= set(available_targets())
    a53 = load_target("zu3eg")
    # calibration: 300 M MACs of MobileNet-v2 take 132 ms (fp32, TVM) on the A53 at its reference clock
    assert a53.estimate_latency_ms(300_000_000, "fp32") == pytest.approx(132, rel=0.01)
    a9 = load_target("zynq-7020")
    assert a9.estimate_latency_ms(300_000_000, "fp32") == pytest.approx(265 * 650 / 667, rel=0.01)
    assert a53.memory("l2") == 1024 * 1024 and a53.memory("ocm") == 256 * 1024


def test_latency_estimate_reads_the_typed_precision():
    from murso_edge.precision import FP32, INT8, INT8_POW2, Precision

    a53 = load_target("zu3eg")  # fp32_gmacs 2.27, int8_gmacs 3.632 at its reference clock 1200 MHz (its YAML)
    macs = 300_000_000
    int8_ms, fp32_ms = macs / 3.632e9 * 1e3, macs / 2.27e9 * 1e3
    assert a53.estimate_latency_ms(macs, INT8) == pytest.approx(int8_ms, rel=1e-12)
    assert a53.estimate_latency_ms(macs, INT8_POW2) == pytest.approx(int8_ms, rel=1e-12)
    assert a53.estimate_latency_ms(macs, FP32) == pytest.approx(fp32_ms, rel=1e-12)
    # weight-only int8 dequantizes and computes in float; 4-bit weights with int8 activations run int8 kernels
    assert a53.estimate_latency_ms(macs, Precision(8, None)) == pytest.approx(fp32_ms, rel=1e-12)
    assert a53.estimate_latency_ms(macs, Precision(4, 8)) == pytest.approx(int8_ms, rel=1e-12)
    assert a53.estimate_latency_ms(macs, "int8") == a53.estimate_latency_ms(macs, INT8)  # a name still reads
    with pytest.raises(ValueError, match="not a precision"):
        a53.estimate_latency_ms(macs, "int-eight")


def test_user_profile_by_path(tmp_path):
    text = load_target("zu3eg").model_dump_json()
    p = tmp_path / "my-board.yaml"
    p.write_text(text.replace('"zu3eg"', '"my-board"'))
    assert load_target(str(p)).name == "my-board"
    from murso_edge.errors import UserError

    with pytest.raises(UserError, match="unknown target"):
        load_target("zynq-9999")


@pytest.fixture(scope="module")
def int8_report(tiny_int8):
    return tiny_int8["out"] / "report.json"


def _gate(report, *extra):
    return runner.invoke(app, ["gate", "--report", str(report), "--target", "zu3eg", *extra])


def test_gate_passes_and_writes_outputs(int8_report, tmp_path):
    rep = json.loads(int8_report.read_text())
    # the tiny untrained model may lose or gain ESA: give the accuracy checks room, keep memory checks real
    r = _gate(
        int8_report,
        "--set",
        "defaults.esa_rel_max=100",
        "--set",
        "defaults.esa_abs_max=100",
        "--out-dir",
        str(tmp_path / "g"),
    )
    assert r.exit_code == 0, r.output
    g = json.loads((tmp_path / "g" / "gate.json").read_text())
    assert g["passed"] and {c["id"] for c in g["checks"]} >= {"param_bytes", "latency_ms_estimate"}
    pb = next(c for c in g["checks"] if c["id"] == "param_bytes")
    assert pb["limit"] == 2 * 1024**3 * 0.25 and pb["margin"] == pb["limit"] - pb["value"]
    junit = (tmp_path / "g" / "junit.xml").read_text()
    assert junit.count("<testcase") == 6 and 'failures="0"' in junit
    md = (tmp_path / "g" / "gate.md").read_text()
    assert "PASSED" in md
    assert rep["degradation"]["esa_rel"] == g["checks"][0]["value"]
    assert g["precision"] == "int8" and g["numerics"] == INT8.record()  # the report's typed precision
    # one renderer: the terminal table shows the cells gate.md has, formatted alike
    from murso_edge.budget.gate import gate_rows

    for desc, status, measured, limit, _margin in gate_rows(g):
        assert f"| {desc} | {status} | {measured} | {limit} |" in md
        assert status in r.output and measured in r.output and limit in r.output
    assert next(c for c in g["checks"] if c["id"] == "latency_ms_estimate")["value"] == pytest.approx(
        g["graph"]["macs"] / 3.632e9 * 1e3,
        rel=1e-12,  # an int8 candidate: zu3eg's int8 rate
    )


def test_gate_fails_with_exit_1_when_budget_tightened(int8_report, tmp_path):
    r = _gate(
        int8_report,
        "--set",
        "defaults.esa_rel_max=100",
        "--set",
        "defaults.esa_abs_max=100",
        "--set",
        "defaults.param_bytes_max=1000",
        "--out-dir",
        str(tmp_path / "g"),
    )
    assert r.exit_code == 1, r.output
    junit = (tmp_path / "g" / "junit.xml").read_text()
    assert 'failures="1"' in junit and "<failure" in junit


def test_gate_exit_2_when_it_cannot_evaluate(int8_report, tmp_path):
    bad = tmp_path / "int8"
    bad.mkdir()
    (bad / "report.json").write_text(int8_report.read_text()[:200])  # truncated
    (bad / "model_int8.onnx").write_bytes((int8_report.parent / "model_int8.onnx").read_bytes())
    r = _gate(bad / "report.json")
    assert r.exit_code == 2 and "malformed report" in r.output
    assert _gate(tmp_path / "nothing.json").exit_code == 2
    r = runner.invoke(app, ["gate", "--report", str(int8_report), "--target", "zynq-9999"])
    assert r.exit_code == 2 and "unknown target" in r.output
    # an artifact changed after quantize no longer matches the report's hash
    (bad / "report.json").write_text(int8_report.read_text())
    data = bytearray((bad / "model_int8.onnx").read_bytes())
    data[-10] ^= 0xFF
    (bad / "model_int8.onnx").write_bytes(bytes(data))
    r = _gate(bad / "report.json")
    assert r.exit_code == 2 and "sha256" in r.output
    r = _gate(int8_report, "--set", "defaults.param_bytes_max=l3")
    assert r.exit_code == 2


def test_gate_outside_the_project_uses_the_shipped_default_budget(int8_report, tmp_path, monkeypatch):
    """Run from a folder without recipes/ (a CI job elsewhere), the gate uses the shipped default budget (it used to
    fail on the relative default path): the same limits as from the project root."""
    monkeypatch.chdir(tmp_path)
    r = _gate(int8_report.resolve(), "--set", "defaults.esa_rel_max=100", "--set", "defaults.esa_abs_max=100",
              "--out-dir", str(tmp_path / "g"))  # fmt: skip
    assert r.exit_code == 0, r.output
    g = json.loads((tmp_path / "g" / "gate.json").read_text())
    pb = next(c for c in g["checks"] if c["id"] == "param_bytes")
    assert pb["limit"] == 2 * 1024**3 * 0.25  # zu3eg: a quarter of its 2 GiB, the shipped default's model_memory
