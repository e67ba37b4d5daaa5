"""Target profiles name the backend that deploys them, and the gate fails a target no backend can deploy (issue 24).

Expectations are written from the issue's facts, not read back from the code: zynq-7000 boards deploy with ncnn on
armv7 (no onnxruntime build exists for 32-bit ARM), Zynq UltraScale+ with onnxruntime on aarch64 (ncnn as an
option), and ncnn's int8 layers take symmetric int8 activations only.
"""

import json

import numpy as np
import pytest
import yaml
from onnx import TensorProto, helper, numpy_helper
from typer.testing import CliRunner

from murso_edge import deploy_targets as dt
from murso_edge.budget.targets import load_target
from murso_edge.cli.main import app
from murso_edge.errors import UserError
from murso_edge.precision import FP32, INT8, Precision

runner = CliRunner()
LOOSE = ["--set", "defaults.esa_rel_max=100", "--set", "defaults.esa_abs_max=100"]  # an untrained tiny model


@pytest.mark.parametrize(
    "name, backend, arch, alternatives",
    [
        ("zynq-7020", "ncnn", "armv7", []),
        ("zynq-7030", "ncnn", "armv7", []),
        ("zu3eg", "onnxruntime", "aarch64", [("ncnn", "aarch64")]),
        ("zu7ev", "onnxruntime", "aarch64", [("ncnn", "aarch64")]),
        ("zu9eg", "onnxruntime", "aarch64", [("ncnn", "aarch64")]),
    ],
)
def test_shipped_profiles_name_their_backend(name, backend, arch, alternatives):
    prof = load_target(name)
    assert dt.deploy_of(prof) == (backend, arch)
    assert [(a.backend, a.arch) for a in prof.deploy.alternatives] == alternatives


def _profile(tmp_path, name="my-board", **deploy):
    data = yaml.safe_load(load_target("zynq-7020").model_dump_json())
    data["name"] = name
    if deploy.get("drop"):
        del data["deploy"]
    else:
        data["deploy"] = {k: v for k, v in deploy.items()} or data["deploy"]
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize(
    "deploy, field, word",
    [
        ({"backend": "tflite", "arch": "armv7"}, "deploy.backend", "tflite"),
        ({"backend": "ncnn", "arch": "mips"}, "deploy.arch", "mips"),
        ({"backend": "ncnn", "arch": "armv7", "alternatives": [{"backend": "tvm", "arch": "armv7"}]},
         "deploy.alternatives.0.backend", "tvm"),
        ({"backend": "ncnn", "arch": "armv7", "target": "x"}, "deploy.target", "target"),
    ],
)  # fmt: skip
def test_unknown_backend_or_arch_is_one_line_naming_file_and_field(tmp_path, deploy, field, word):
    p = _profile(tmp_path, **deploy)
    with pytest.raises(UserError) as e:
        load_target(str(p))
    msg = str(e.value)
    assert str(p) in msg and f"field '{field}'" in msg and word in msg and "\n" not in msg
    # the gate: exit 2 (could not evaluate), not 1 (exceeded)
    r = runner.invoke(app, ["gate", "--report", str(tmp_path / "r.json"), "--target", str(p)])
    assert r.exit_code == 2 and f"field '{field}'" in r.output


def test_unknown_backend_in_throughput_rates_refused(tmp_path):
    data = yaml.safe_load(load_target("zu3eg").model_dump_json())
    data["throughput"]["backends"] = {"armnn": {"fp32_gmacs": 1.0, "calibration": "x"}}
    p = tmp_path / "b.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(UserError, match=r"field 'throughput.backends'.*armnn"):
        load_target(str(p))


def test_latency_uses_the_deploying_backends_figures(tmp_path, monkeypatch):
    macs = 300_000_000
    a9 = load_target("zynq-7020")  # 1.13 fp32 / 1.808 int8 GMAC/s at 650 MHz, clock 667 MHz (its YAML)
    int8_ms, fp32_ms = macs / (1.808e9 * 667 / 650) * 1e3, macs / (1.13e9 * 667 / 650) * 1e3
    assert a9.estimate_latency_ms(macs, INT8) == pytest.approx(int8_ms, rel=1e-12)  # ncnn runs int8 on armv7
    assert a9.estimate_latency_ms(macs, FP32) == pytest.approx(fp32_ms, rel=1e-12)
    # a backend's own measured figure replaces the generic one, for that backend only
    data = yaml.safe_load(a9.model_dump_json())
    data["throughput"]["backends"] = {"ncnn": {"int8_gmacs": 3.0, "calibration": "measured on my board"}}
    p = tmp_path / "a9.yaml"
    p.write_text(yaml.safe_dump(data))
    own = load_target(str(p))
    assert own.estimate_latency_ms(macs, INT8) == pytest.approx(macs / (3.0e9 * 667 / 650) * 1e3, rel=1e-12)
    assert own.estimate_latency_ms(macs, FP32) == pytest.approx(fp32_ms, rel=1e-12)  # no fp32 figure: generic
    # where the deploying backend has no integer kernels on the arch, an int8 model runs at the float rate
    no_int8 = dt.Backend("ncnn", ("armv7",), (), ("int8-symmetric",), "x")
    monkeypatch.setitem(dt.BACKENDS, "ncnn", no_int8)
    assert a9.estimate_latency_ms(macs, INT8) == pytest.approx(fp32_ms, rel=1e-12)


def _qdq_graph(zp: np.ndarray | None):
    """x -> QuantizeLinear(scale 0.1, zero point zp) -> DequantizeLinear -> y, plus a weight quantized in-graph."""
    inits = [numpy_helper.from_array(np.array(0.1, np.float32), "s"),
             numpy_helper.from_array(np.ones((2, 2), np.float32), "w")]  # fmt: skip
    q_in = ["x", "s"]
    if zp is not None:
        inits.append(numpy_helper.from_array(zp, "zp"))
        q_in.append("zp")
    wzp = numpy_helper.from_array(np.array(0, np.int8), "wzp")  # the weight's own (int8) zero point: not an activation
    nodes = [
        helper.make_node("QuantizeLinear", q_in, ["xq"], name="qx"),
        helper.make_node("DequantizeLinear", q_in[:1] and ["xq", *q_in[1:]], ["y"], name="dqx"),
        helper.make_node("QuantizeLinear", ["w", "s", "wzp"], ["wq"], name="qw"),
    ]
    g = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 2])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 2])], [*inits, wzp],
    )  # fmt: skip
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


@pytest.mark.parametrize(
    "zp, expected",
    [
        (np.array(0, np.int8), "int8-symmetric"),
        (np.array(3, np.int8), "int8-asymmetric"),
        (np.array(128, np.uint8), "uint8-asymmetric"),  # centred, but still an offset ncnn has no field for
        (np.array(0, np.uint8), "uint8-asymmetric"),
        (None, "uint8-asymmetric"),  # ONNX's default zero point is uint8 0
    ],
)
def test_activation_format_read_from_the_artifact(zp, expected):
    assert dt.activation_format(_qdq_graph(zp)).name == expected


def test_numerics_each_backend_runs():
    sym, asym, none = (
        dt.ActivationFormat("int8", True),
        dt.ActivationFormat("uint8", False),
        dt.ActivationFormat(None, True),
    )
    assert dt.numerics_refusal("ncnn", "armv7", INT8, sym) is None
    assert dt.numerics_refusal("ncnn", "armv7", FP32, none) is None
    assert dt.numerics_refusal("ncnn", "armv7", Precision(8, None), none) is None  # weight-only: float compute
    assert dt.numerics_refusal("ncnn", "armv7", Precision(4, 8), sym) is None  # 4-bit codes fit int8 layers
    line = dt.numerics_refusal("ncnn", "armv7", INT8, asym)
    assert "activations: {dtype: int8, symmetric: true}" in line and "uint8 asymmetric" in line
    assert "8-bit activations" in dt.numerics_refusal("ncnn", "aarch64", Precision(8, 16), sym)
    assert dt.numerics_refusal("onnxruntime", "aarch64", INT8, asym) is None
    assert dt.numerics_refusal("onnxruntime", "aarch64", INT8, sym) is None
    assert "no armv7 build" in dt.numerics_refusal("onnxruntime", "armv7", FP32, none)


def _gate(report, target, out, *extra):
    r = runner.invoke(app, ["gate", "--report", str(report), "--target", str(target), *LOOSE, "--out-dir", str(out),
                            *extra])  # fmt: skip
    g = json.loads((out / "gate.json").read_text()) if (out / "gate.json").is_file() else None
    return r, g


def test_gate_fails_a_uint8_candidate_on_zynq_and_names_the_recipe_setting(tiny_int8, tmp_path):
    """The tiny fixture quantizes with the default activations (uint8 asymmetric): no zynq-7000 backend runs it."""
    report = tiny_int8["out"] / "report.json"
    r, g = _gate(report, "zynq-7020", tmp_path / "g")
    assert r.exit_code == 1, r.output
    assert all(c["status"] != "fail" for c in g["checks"])  # every budget check passes: the backend alone fails it
    assert not g["passed"] and g["deploy"]["backend"] == "ncnn" and g["deploy"]["status"] == "fail"
    assert g["deploy"]["activations"] == "uint8-asymmetric"
    lines = [x for x in r.output.splitlines() if x.startswith("no backend deploys zynq-7020")]
    assert len(lines) == 1 and "activations: {dtype: int8, symmetric: true}" in lines[0]
    junit = (tmp_path / "g" / "junit.xml").read_text()
    assert 'name="deploy_backend"' in junit and 'failures="1"' in junit and junit.count("<testcase") == 6
    assert "no backend deploys zynq-7020" in (tmp_path / "g" / "gate.md").read_text()
    # its float twin is runnable there (ncnn fp32)
    r, g = _gate(report, "zynq-7020", tmp_path / "g32", "--candidate", "fp32")
    assert r.exit_code == 0, r.output
    assert g["passed"] and (g["deploy"]["backend"], g["deploy"]["arch"]) == ("ncnn", "armv7")


def test_gate_names_onnxruntime_on_zu3eg_and_says_the_ncnn_alternative_cannot(tiny_int8, tmp_path):
    r, g = _gate(tiny_int8["out"] / "report.json", "zu3eg", tmp_path / "g")
    assert r.exit_code == 0, r.output
    assert (g["deploy"]["backend"], g["deploy"]["arch"], g["deploy"]["status"]) == ("onnxruntime", "aarch64", "pass")
    alt = g["deploy"]["alternatives"]
    assert [(a["backend"], a["arch"], a["status"]) for a in alt] == [("ncnn", "aarch64", "fail")]
    assert "deployed on zu3eg by onnxruntime (aarch64)" in r.output
    assert "onnxruntime/aarch64" in r.output.splitlines()[0] or "onnxruntime/aarch64" in r.output
    assert "Deploy backend: deployed on zu3eg by onnxruntime (aarch64)" in (tmp_path / "g" / "gate.md").read_text()


@pytest.mark.parametrize(
    "deploy, words",
    [({"drop": True}, "names no deploy backend"), ({"backend": "onnxruntime", "arch": "armv7"}, "no armv7 build")],
)
def test_a_target_without_a_backend_does_not_pass(tiny_int8, tmp_path, deploy, words):
    prof = _profile(tmp_path, **deploy)
    r, g = _gate(tiny_int8["out"] / "report.json", prof, tmp_path / "g", "--candidate", "fp32")
    assert r.exit_code == 1, r.output
    assert not g["passed"] and g["deploy"]["status"] == "fail" and words in g["deploy"]["reason"]
    assert sum(line.startswith("no backend deploys my-board") for line in r.output.splitlines()) == 1


@pytest.fixture(scope="module")
def tiny_int8_symmetric(tmp_path_factory, tiny_checkpoint):
    """The tiny model quantized with symmetric int8 activations (what ncnn's int8 layers take)."""
    d = tmp_path_factory.mktemp("tiny_sym")
    cal = d / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    rec = d / "sym.yaml"
    ptq = {"kind": "ptq", "name": "int8", "activations": {"dtype": "int8", "symmetric": True}}
    rec.write_text(yaml.safe_dump({"format_version": 2, "model": {"path": str(tiny_checkpoint)}, "eval": {"n": 12},
                                   "calibration": str(cal), "stages": [{"kind": "fold_bn"}, ptq],
                                   "output": str(d / "out")}))  # fmt: skip
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    assert r.exit_code == 0, r.output
    return d / "out" / "report.json"


def test_gate_passes_a_symmetric_int8_candidate_on_zynq_via_ncnn(tiny_int8_symmetric, tmp_path):
    r, g = _gate(tiny_int8_symmetric, "zynq-7020", tmp_path / "g")
    assert r.exit_code == 0, r.output
    assert g["passed"] and g["deploy"]["status"] == "pass" and g["deploy"]["activations"] == "int8-symmetric"
    assert "deployed on zynq-7020 by ncnn (armv7)" in r.output and "murso-run" in r.output
    lat = next(c for c in g["checks"] if c["id"] == "latency_ms_estimate")["value"]
    assert lat == pytest.approx(g["graph"]["macs"] / (1.808e9 * 667 / 650) * 1e3, rel=1e-12)  # the int8 rate


def test_deploy_of_a_profile_without_deploy_is_a_user_error(tmp_path):
    prof = load_target(str(_profile(tmp_path, drop=True)))
    assert prof.deploy is None
    with pytest.raises(UserError, match="names no deploy backend"):
        dt.deploy_of(prof)
