"""Deploy backends behind one seam (issue 24): both write a verified bundle; the ncnn int8 files carry the candidate's
own integers and scales; what cannot be carried exactly is refused in one line, before anything is written."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import onnx
import pytest
import torch
import yaml
from onnx import numpy_helper
from typer.testing import CliRunner

from murso_edge.board import runtime as board
from murso_edge.cli.main import app
from murso_edge.export.backends import deploy_defaults
from murso_edge.runner_build import runner_binary

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
needs_ncnn = pytest.mark.skipif(
    not all(__import__("importlib").util.find_spec(m) for m in ("ncnn", "pnnx")),
    reason="the ncnn and pnnx wheels are not installed (pip install 'murso-edge[ncnn]')",
)
INT8_TAG = 0x000D4B38  # ncnn ModelBin: the flag before an int8 weight blob (src/modelbin.cpp upstream)


@pytest.fixture(scope="module")
def sym_int8(tmp_path_factory, tiny_checkpoint):
    """The tiny model quantized the int8-armv7 way: per-channel int8 weights, symmetric int8 activations, float stem."""
    d = tmp_path_factory.mktemp("sym_int8")
    cal = d / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    arm = yaml.safe_load((ROOT / "recipes" / "int8-armv7.yaml").read_text())
    rec = d / "int8-armv7.yaml"
    arm.update(model={"path": str(tiny_checkpoint)}, eval={"n": 12}, calibration=str(cal), output=str(d / "out"))
    rec.write_text(yaml.safe_dump(arm))
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    assert r.exit_code == 0, r.output
    return rec


def _export(rec: Path, out: Path, *args: str):
    return runner.invoke(app, ["export", "--recipe", str(rec), "--out", str(out), *args])


@pytest.fixture(scope="module")
def bundles(tmp_path_factory, sym_int8):
    if not all(__import__("importlib").util.find_spec(m) for m in ("ncnn", "pnnx")):
        pytest.skip("the ncnn and pnnx wheels are not installed (pip install 'murso-edge[ncnn]')")
    d = tmp_path_factory.mktemp("bundles")
    out = {}
    for name, args in {
        "ort": ("--backend", "onnxruntime", "--arch", "aarch64"),
        "ncnn": ("--backend", "ncnn", "--arch", "armv7"),
        "ncnn_fp32": ("--backend", "ncnn", "--candidate", "fp32"),
    }.items():
        r = _export(sym_int8, d / name, *args)
        assert r.exit_code == 0, r.output
        out[name] = d / name
    return out


@needs_ncnn
def test_both_backends_write_a_verified_bundle_whose_manifest_lists_every_file(bundles):
    for name, expect in {
        "ort": {"decoding.json", "model.onnx", "model.qdq.onnx", "preprocess.json", "run.py"},
        "ncnn": {"decoding.json", "model.ncnn.bin", "model.ncnn.param", "ncnn.json", "preprocess.json"},
    }.items():
        b = bundles[name]
        if name == "ncnn" and runner_binary("armv7") is not None:
            expect = expect | {"murso-run"}  # the board program rides in the bundle once it is built for the arch
        man = board.verify_bundle(b, strict=True)  # every listed file's sha256, nothing unlisted, digest sealed
        assert set(man["files"]) == expect == {p.name for p in b.iterdir()} - {board.MANIFEST}
        assert man["format_version"] == board.BUNDLE_FORMAT_VERSION
    ort_man = json.loads((bundles["ort"] / board.MANIFEST).read_text())
    ncnn_man = json.loads((bundles["ncnn"] / board.MANIFEST).read_text())
    assert (ort_man["backend"], ort_man["arch"]) == ("onnxruntime", "aarch64")
    assert (ncnn_man["backend"], ncnn_man["arch"], ncnn_man["model"]) == ("ncnn", "armv7", "model.ncnn.param")
    assert json.loads((bundles["ort"] / "decoding.json").read_text())["in_graph"] is True
    dec = json.loads((bundles["ncnn"] / "decoding.json").read_text())
    assert dec["in_graph"] is False and len(dec["bin_quaternions"]) == 4**3
    cfg = json.loads((bundles["ncnn"] / "ncnn.json").read_text())
    assert cfg["outputs"]["position"]["length"] == 3 and cfg["outputs"]["orientation"]["length"] == 4**3
    assert cfg["int8"]["float_layers"] == ["features.0.0"]  # keep_float of recipes/int8-armv7.yaml, fp32 in ncnn
    assert cfg["int8"]["layers"] == 52 + 2 - 1  # every Conv and both head Gemms but the stem
    # an edited ncnn file is refused like an edited ONNX one
    bad = bundles["ncnn"].parent / "tampered"
    bad.mkdir()
    for p in bundles["ncnn"].iterdir():
        (bad / p.name).write_bytes(p.read_bytes())
    (bad / "model.ncnn.param").write_text((bad / "model.ncnn.param").read_text().replace("6.0", "5.0", 1))
    with pytest.raises(board.BundleError, match="sha256 does not match"):
        board.verify_bundle(bad)


def _read_param(path: Path) -> list[tuple[str, str, list[str], dict[str, str]]]:
    layers = []
    for ln in path.read_text().splitlines()[2:]:
        t = ln.split()
        nb, nt = int(t[2]), int(t[3])
        layers.append((t[0], t[1], t[4 + nb : 4 + nb + nt], dict(kv.split("=", 1) for kv in t[4 + nb + nt :])))
    return layers


def _int8_blobs(bundle: Path) -> dict[str, dict[str, np.ndarray]]:
    """An independent reader of the bin: per weighted layer, its weight codes (or floats) and int8 scales."""
    data, pos, out = (bundle / "model.ncnn.bin").read_bytes(), 0, {}

    def take(n: int) -> bytes:
        nonlocal pos
        pos += n
        return data[pos - n : pos]

    for typ, name, _, p in _read_param(bundle / "model.ncnn.param"):
        if typ not in ("Convolution", "ConvolutionDepthWise", "InnerProduct"):
            continue
        fc = typ == "InnerProduct"
        n_out, size, bias = int(p["0"]), int(p["2" if fc else "6"]), int(p.get("1" if fc else "5", 0))
        (tag,) = struct.unpack("<I", take(4))
        rec: dict[str, np.ndarray] = {}
        if tag == INT8_TAG:
            rec["codes"] = np.frombuffer(take(size), np.int8)
            take(-size % 4)
        else:
            assert tag == 0
            rec["float"] = np.frombuffer(take(4 * size), "<f4")
        if bias:
            rec["bias"] = np.frombuffer(take(4 * n_out), "<f4")
        if int(p.get("8", 0)):
            rec["weight_scales"] = np.frombuffer(take(4 * n_out), "<f4")
            rec["input_scale"] = np.frombuffer(take(4), "<f4")
        out[name] = rec
    assert pos == len(data)
    return out


@needs_ncnn
def test_ncnn_int8_weights_and_scales_are_the_candidates_own(bundles, sym_int8):
    """Recomputed from the QDQ ONNX's initializers: the int8 codes of each layer's weight DequantizeLinear, 1 / its
    scales, and 1 / the scale of the QuantizeLinear feeding the layer's input."""
    cfg = json.loads((bundles["ncnn"] / "ncnn.json").read_text())
    blobs = _int8_blobs(bundles["ncnn"])
    proto = onnx.load(str(Path(yaml.safe_load(sym_int8.read_text())["output"]) / "model_int8.onnx"))
    inits = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    made_by = {o: n for n in proto.graph.node for o in n.output}
    nodes = {n.name: n for n in proto.graph.node}
    checked = 0
    for rec in cfg["layers"]:
        node, blob = nodes[rec["onnx"]], blobs[rec["ncnn"]]
        if rec["precision"] == "fp32":
            assert "codes" not in blob and rec["module"] == "features.0.0"
            continue
        w_dq = made_by[node.input[1]]
        assert w_dq.op_type == "DequantizeLinear"
        codes, w_scale = inits[w_dq.input[0]], inits[w_dq.input[1]]
        assert codes.dtype == np.int8 and not inits[w_dq.input[2]].any()
        np.testing.assert_array_equal(blob["codes"], codes.reshape(-1))
        np.testing.assert_allclose(
            blob["weight_scales"] * np.broadcast_to(w_scale, blob["weight_scales"].shape), 1, 1e-6
        )
        x_dq = made_by[node.input[0]]
        x_q = made_by[x_dq.input[0]]
        assert x_q.op_type == "QuantizeLinear" and inits[x_q.input[2]].dtype == np.int8 and inits[x_q.input[2]] == 0
        np.testing.assert_allclose(blob["input_scale"][0] * inits[x_q.input[1]], 1, 1e-6)
        checked += 1
    assert checked == 53


@needs_ncnn
def test_ncnn_int8_heads_match_onnxruntime_on_synthetic_images(bundles, sym_int8):
    from murso_edge.data.preprocess import to_input
    from murso_edge.data.sources import open_dataset
    from murso_edge.export.backends.ncnn_run import NcnnPosePredictor
    from murso_edge.runtime.ort import OrtPosePredictor

    art = Path(yaml.safe_load(sym_int8.read_text())["output"]) / "model_int8.onnx"
    o, n = OrtPosePredictor(art), NcnnPosePredictor(bundles["ncnn"])
    ds = open_dataset("synthetic", "test", o.meta, 4)
    x = np.stack([to_input(ds[i].image, o.meta.preprocessing) for i in range(4)])
    (p1, o1), (p2, o2) = o.raw(x), n.raw(x)
    # same integers, same scales: the heads agree to a small share of their spread (ncnn adds residuals in float)
    assert np.abs(p1 - p2).max() <= 0.02 * np.abs(p1).max()
    assert np.abs(o1 - o2).max() <= 0.02 * np.abs(o1).max()


@needs_ncnn
def test_uint8_candidate_is_refused_in_one_line_naming_the_setting_and_nothing_is_written(tiny_int8, tmp_path):
    out = tmp_path / "b"
    r = _export(tiny_int8["recipe"], out, "--backend", "ncnn", "--arch", "armv7")
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "asymmetric uint8" in lines[0]
    assert "activations: {dtype: int8, symmetric: true}" in lines[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("--backend", "tflite"), "unknown backend"),
        (("--backend", "onnxruntime", "--arch", "armv7"), "no armv7 wheel of onnxruntime"),
        (("--backend", "ncnn", "--arch", "riscv64"), "unknown arch"),
    ],
)
def test_unknown_backend_or_arch_is_one_line_and_exit_2(tmp_path, args, says):
    r = runner.invoke(app, ["export", "--report", str(tmp_path / "report.json"), "--out", str(tmp_path / "b"), *args])
    assert r.exit_code == 2 and says in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "b").exists()


def test_deploy_defaults_read_the_target_profile():
    assert deploy_defaults(None) == ("onnxruntime", None)
    assert deploy_defaults(SimpleNamespace(deploy={"backend": "ncnn", "arch": "armv7"})) == ("ncnn", "armv7")
    assert deploy_defaults(SimpleNamespace(deploy=SimpleNamespace(backend="onnxruntime", arch="aarch64"))) == (
        "onnxruntime",
        "aarch64",
    )
    assert deploy_defaults(SimpleNamespace(deploy=None)) == ("onnxruntime", None)


@needs_ncnn
def test_run_py_refuses_an_ncnn_bundle_in_one_line(bundles, tmp_path):
    man = board.verify_bundle(bundles["ncnn"])
    with pytest.raises(board.BundleError, match="'ncnn' bundle: run it with murso-run"):
        board.open_session(bundles["ncnn"], man, 1)


@needs_ncnn
def test_ncnn_fp32_bundle_matches_the_folded_torch_model(bundles, sym_int8):
    from murso_edge.export.backends.ncnn_run import NcnnPosePredictor
    from murso_edge.runtime.ort import OrtPosePredictor

    cfg = json.loads((bundles["ncnn_fp32"] / "ncnn.json").read_text())
    assert cfg["precision"] == "fp32" and cfg["int8"]["layers"] == 0
    art = Path(yaml.safe_load(sym_int8.read_text())["output"]) / "model_fp32.onnx"
    o, n = OrtPosePredictor(art), NcnnPosePredictor(bundles["ncnn_fp32"])
    x = np.random.default_rng(0).uniform(-2, 2, (3, 3, 40, 64)).astype(np.float32)
    (p1, o1), (p2, o2) = o.raw(x), n.raw(x)
    np.testing.assert_allclose(p2, p1, rtol=0, atol=1e-4 * np.abs(p1).max())
    np.testing.assert_allclose(o2, o1, rtol=0, atol=1e-4 * np.abs(o1).max())


@pytest.mark.slow
@needs_ncnn
def test_ncnn_fp32_of_the_reference_model_matches_torch(tmp_path):
    """The shipped 8-bin model through the ncnn backend, against torch itself: raw heads and decoded poses."""
    from murso_edge.data.preprocess import to_input
    from murso_edge.data.sources import open_dataset
    from murso_edge.export.backends import ExportJob
    from murso_edge.export.backends import ncnn as ncnn_backend
    from murso_edge.export.onnx_graph import export_onnx
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.precision import Precision

    model, meta = load_checkpoint(ROOT / "models" / "reference-8bins.pt")
    proto = export_onnx(model, meta)
    job = ExportJob(tmp_path, {}, tmp_path / "m.onnx", proto, meta, Precision(), "x86_64")
    stage = tmp_path / "stage"
    stage.mkdir()
    ncnn_backend.build(job, stage)
    import ncnn

    cfg = json.loads((stage / "ncnn.json").read_text())
    net = ncnn.Net()
    for k, v in cfg["options"].items():
        setattr(net.opt, k, v)
    net.load_param(str(stage / "model.ncnn.param"))
    net.load_model(str(stage / "model.ncnn.bin"))
    ds = open_dataset("synthetic", "test", meta, 4)
    x = np.stack([to_input(ds[i].image, meta.preprocessing) for i in range(4)])
    with torch.no_grad():
        pos, ori = (t.numpy() for t in model.eval()(torch.from_numpy(x)))
    for i in range(4):
        ex = net.create_extractor()
        ex.input(cfg["input"]["blob"], ncnn.Mat(x[i]))
        p = np.array(ex.extract(cfg["outputs"]["position"]["blob"])[1])
        o = np.array(ex.extract(cfg["outputs"]["orientation"]["blob"])[1])
        assert np.abs(p - pos[i]).max() < 1e-4  # the pnnx trial: 2e-5 on pos, 3e-4 on the logits
        assert np.abs(o - ori[i]).max() < 1e-3


@needs_ncnn
def test_ncnn_export_is_deterministic(bundles, sym_int8, tmp_path):
    r = _export(sym_int8, tmp_path / "again", "--backend", "ncnn", "--arch", "armv7")
    assert r.exit_code == 0, r.output
    first = json.loads((bundles["ncnn"] / board.MANIFEST).read_text())
    again = json.loads((tmp_path / "again" / board.MANIFEST).read_text())
    assert again["files"] == first["files"] and again["bundle_digest"] == first["bundle_digest"]


@pytest.mark.slow
@needs_ncnn
def test_ncnn_carries_a_pow2_qat_candidate(tmp_path):
    """A torchao PT2E candidate (dynamo-exported QDQ, per-tensor power-of-two scales, int8 activations) maps like a
    PTQ one: every layer int8, every ncnn scale a power of two, the heads as onnxruntime computes them."""
    import onnxruntime as ort

    from murso_edge.export.backends import ExportJob
    from murso_edge.export.backends import ncnn as ncnn_backend
    from murso_edge.export.onnx_graph import get_meta
    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing
    from murso_edge.precision import Precision
    from murso_edge.qat.export import export_qdq
    from murso_edge.qat.prepare import calibrate, convert, prepare_qat_model
    from murso_edge.qat.scheme import QatScheme

    torch.manual_seed(0)
    model = MobileURSONet(bins=4, position_encoding="uv_logz").eval()
    meta = CheckpointMeta(model=model.config, preprocessing=Preprocessing(input_width=64, input_height=40))
    prepared, _ = prepare_qat_model(model, QatScheme(weights="per_tensor", activations="int8", pow2=True), (40, 64))
    rng = np.random.default_rng(0)
    calibrate(prepared, [rng.standard_normal((4, 3, 40, 64)).astype(np.float32) for _ in range(2)])
    path = tmp_path / "model_qat.onnx"
    export_qdq(convert(prepared), meta, path)
    proto = onnx.load(str(path))
    stage = tmp_path / "stage"
    stage.mkdir()
    job = ExportJob(tmp_path, {}, path, proto, get_meta(proto), Precision(weights=8, activations=8), "armv7")
    ncnn_backend.build(job, stage)
    cfg = json.loads((stage / "ncnn.json").read_text())
    assert cfg["int8"]["layers"] == 54 and cfg["int8"]["float_layers"] == []
    for blob in _int8_blobs(stage).values():
        for s in (blob["weight_scales"], blob["input_scale"]):
            assert np.all(np.exp2(np.round(np.log2(s))) == s)  # ncnn's reciprocal of a 2^k scale is 2^-k
    import ncnn

    net = ncnn.Net()
    for k, v in cfg["options"].items():
        setattr(net.opt, k, v)
    net.load_param(str(stage / "model.ncnn.param"))
    net.load_model(str(stage / "model.ncnn.bin"))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = rng.uniform(-2, 2, (2, 3, 40, 64)).astype(np.float32)
    pos, ori = sess.run(["pos", "ori"], {"image": x})
    for i in range(2):
        ex = net.create_extractor()
        ex.input(cfg["input"]["blob"], ncnn.Mat(x[i]))
        p = np.array(ex.extract(cfg["outputs"]["position"]["blob"])[1])
        o = np.array(ex.extract(cfg["outputs"]["orientation"]["blob"])[1])
        assert np.abs(p - pos[i]).max() <= 0.02 * np.abs(pos).max()
        assert np.abs(o - ori[i]).max() <= 0.02 * np.abs(ori).max()


def test_weights_with_a_zero_point_are_refused_by_layer(sym_int8):
    from murso_edge.errors import UserError
    from murso_edge.export.backends.ncnn import read_qdq

    proto = onnx.load(str(Path(yaml.safe_load(sym_int8.read_text())["output"]) / "model_int8.onnx"))
    read_qdq(proto, "m.onnx")  # the symmetric candidate maps
    made_by = {o: n for n in proto.graph.node for o in n.output}
    conv = next(n for n in proto.graph.node if n.op_type == "Conv" and made_by.get(n.input[1]) is not None)
    zp_name = made_by[conv.input[1]].input[2]
    init = next(i for i in proto.graph.initializer if i.name == zp_name)
    zp = numpy_helper.to_array(init).copy()
    zp.flat[0] = 1
    init.CopyFrom(numpy_helper.from_array(zp, zp_name))
    with pytest.raises(UserError, match=r"features\.1\.conv\.0\.0: weights are not symmetric int8 \(zero point"):
        read_qdq(proto, "m.onnx")


@needs_ncnn
def test_a_signed_ncnn_bundle_verifies_with_the_public_key_and_refuses_another(bundles, sym_int8, tmp_path):
    pytest.importorskip("cryptography")
    for k in ("k", "other"):
        assert runner.invoke(app, ["keygen", "--out", str(tmp_path / k)]).exit_code == 0
    r = _export(sym_int8, tmp_path / "b", "--backend", "ncnn", "--sign-key", str(tmp_path / "k"))
    assert r.exit_code == 0, r.output
    man = board.verify_bundle(tmp_path / "b", key=board.read_public_key(tmp_path / "k.pub"))
    assert man["signature"]["algorithm"] == "ed25519" and man["backend"] == "ncnn"
    with pytest.raises(board.BundleError):
        board.verify_bundle(tmp_path / "b", key=board.read_public_key(tmp_path / "other.pub"))
