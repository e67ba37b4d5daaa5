"""Deploy bundle: in-graph decoding equals the toolkit's decoding, the board runtime reproduces the report's int8
ESA from image files without torch, and a tampered bundle is refused."""

import json
import subprocess
import sys

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import yaml
from onnx import TensorProto, helper
from typer.testing import CliRunner

from murso_edge.cli.main import app
from murso_edge.export.decode_graph import append_decoding
from murso_edge.model.orientation import OrientationBins, decode_regression, decode_soft
from murso_edge.model.ursonet import decode_position

runner = CliRunner()


def _heads_graph(k):
    """A graph whose outputs 'pos' and 'ori' are its inputs: decoding alone."""
    g = helper.make_graph(
        [helper.make_node("Identity", ["pos_in"], ["pos"]), helper.make_node("Identity", ["ori_in"], ["ori"])],
        "heads",
        [
            helper.make_tensor_value_info("pos_in", TensorProto.FLOAT, ["b", 3]),
            helper.make_tensor_value_info("ori_in", TensorProto.FLOAT, ["b", k]),
        ],
        [
            helper.make_tensor_value_info("pos", TensorProto.FLOAT, ["b", 3]),
            helper.make_tensor_value_info("ori", TensorProto.FLOAT, ["b", k]),
        ],
    )
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


@pytest.mark.parametrize(("bins", "enc"), [(8, "uv_logz"), (4, "xyz"), (None, "uv_logz")])
def test_in_graph_decoding_matches_toolkit(bins, enc):
    k = 4 if bins is None else bins**3
    rng = np.random.default_rng(0)
    ori = (rng.normal(size=(64, k)) * (1.0 if bins is None else 4.0)).astype(np.float32)
    pos = np.c_[rng.normal(size=(64, 2)) * 0.1, rng.uniform(1.0, 3.0, 64)].astype(np.float32)
    m = append_decoding(_heads_graph(k), bins, enc)
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    t, q = sess.run(["position", "quaternion"], {"pos_in": pos, "ori_in": ori})
    ref_q = (
        decode_regression(torch.from_numpy(ori))
        if bins is None
        else decode_soft(torch.from_numpy(ori), OrientationBins(bins))
    ).numpy()
    ref_t = decode_position(torch.from_numpy(pos), enc).numpy()
    assert np.allclose(t, ref_t, rtol=1e-5, atol=1e-5)
    sign = np.sign((q * ref_q).sum(1, keepdims=True))
    assert np.abs(q * sign - ref_q).max() < 2e-4
    assert (q[:, 0] >= 0).all()


def test_in_graph_decoding_of_two_bins_average():
    """Equal logits on two bins 'h_a, h_b' decode to their Markley average (computed with numpy's eigh here)."""
    ob = OrientationBins(8)
    a, b = 300, 301
    ori = np.full((1, 512), -30.0, np.float32)
    ori[0, [a, b]] = 0.0
    m = append_decoding(_heads_graph(512), 8, "xyz")
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    _, q = sess.run(None, {"pos_in": np.zeros((1, 3), np.float32), "ori_in": ori})
    h = ob.quaternions[[a, b]]
    mat = 0.5 * (np.outer(h[0], h[0]) + np.outer(h[1], h[1]))
    ref = np.linalg.eigh(mat)[1][:, -1]
    assert abs(abs(float(q[0] @ ref)) - 1.0) < 1e-5


def _synth_test_images(out, checkpoint) -> None:
    """The quantize report's evaluation images (synthetic test split, seed 3, 12 of them), written losslessly."""
    args = ["synth", "--out", str(out), "--n", "12", "--seed", "3", "--size", "64x40"]
    r = runner.invoke(app, [*args, "--scene-from", str(checkpoint), "--ext", "png", "--split", "test"])
    assert r.exit_code == 0, r.output


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, tiny_checkpoint, tiny_int8):
    d = tmp_path_factory.mktemp("bundle")
    (d / "int8").symlink_to(tiny_int8["out"])
    rec = tiny_int8["recipe"]
    r = runner.invoke(app, ["export", "--recipe", str(rec), "--out", str(d / "bundle"), "--target", "zu3eg"])
    assert r.exit_code == 0, r.output
    # the quantize report's evaluation images (synthetic test split, seed 3), written losslessly to disk
    _synth_test_images(d / "test", tiny_checkpoint)
    return d


def _run_board(bundle_dir, images, out, block_torch=True):
    code = (
        "import sys, runpy; sys.modules['torch'] = None; sys.argv = sys.argv[1:]; "
        "runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    cmd = [
        sys.executable,
        "-c",
        code,
        str(bundle_dir / "run.py"),
        "--bundle",
        str(bundle_dir),
        "--images",
        str(images),
        "--out",
        str(out),
        "--timing",
        str(out.with_suffix(".timing.csv")),
    ]
    return subprocess.run(cmd if block_torch else cmd[3:], capture_output=True, text=True)


def test_bundle_contents_and_manifest(bundle):
    files = sorted(p.name for p in (bundle / "bundle").iterdir())
    assert files == ["decoding.json", "manifest.json", "model.onnx", "model.qdq.onnx", "preprocess.json", "run.py"]
    man = json.loads((bundle / "bundle" / "manifest.json").read_text())
    assert set(man["files"]) == {"decoding.json", "model.onnx", "model.qdq.onnx", "preprocess.json", "run.py"}
    assert man["target"]["name"] == "zu3eg" and "onnxruntime" in man["versions"]
    assert man["model_card"]["int8"]["n_images"] == 12
    assert man["graph"]["pre_optimized"] and man["graph"]["portable_model"] == "model.qdq.onnx"
    for name in ("model.onnx", "model.qdq.onnx"):
        m = onnx.load(str(bundle / "bundle" / name))
        assert [o.name for o in m.graph.output] == ["position", "quaternion"]
    qdq = onnx.load(str(bundle / "bundle" / "model.qdq.onnx"))
    assert {n.domain for n in qdq.graph.node} <= {"", "ai.onnx"}  # standard operators only: portable to TVM etc.
    opt = onnx.load(str(bundle / "bundle" / "model.onnx"))
    domains = {n.domain for n in opt.graph.node}
    assert "com.microsoft" in domains and "com.microsoft.nchwc" not in domains  # fused int8, no x86-only layout


def test_pre_optimized_graph_is_what_the_host_evaluates(bundle):
    """The board runs model.onnx unoptimised; the host's portable session over model.qdq.onnx gives the same bits."""
    import numpy as np
    import onnxruntime as ort

    from murso_edge.export.ort_optimize import portable_session

    shape = json.loads((bundle / "bundle" / "manifest.json").read_text())["inputs"]["image"][1:]
    x = np.random.default_rng(0).normal(size=(2, *shape)).astype(np.float32)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    board = ort.InferenceSession(str(bundle / "bundle" / "model.onnx"), opts, providers=["CPUExecutionProvider"])
    host = portable_session(bundle / "bundle" / "model.qdq.onnx")
    for a, b in zip(board.run(None, {"image": x}), host.run(None, {"image": x})):
        np.testing.assert_array_equal(a, b)
    dec = json.loads((bundle / "bundle" / "decoding.json").read_text())
    assert len(dec["bin_quaternions"]) == 64 and len(dec["redundant_bins"]) > 0


def test_board_runtime_reproduces_report_esa_without_torch(bundle):
    out = bundle / "sub.csv"
    p = _run_board(bundle / "bundle", bundle / "test" / "images" / "test", out)
    assert p.returncode == 0, p.stderr
    assert len(out.read_text().splitlines()) == 12
    assert len(out.with_suffix(".timing.csv").read_text().splitlines()) == 13
    r = runner.invoke(
        app,
        [
            "score",
            "--submission",
            str(out),
            "--labels",
            str(bundle / "test" / "test.json"),
            "--json",
            str(bundle / "s.json"),
        ],
    )
    assert r.exit_code == 0, r.output
    got = json.loads((bundle / "s.json").read_text())
    want = json.loads((bundle / "int8" / "report.json").read_text())["int8"]
    assert got["n_images"] == 12
    assert got["esa"] == pytest.approx(want["esa"], abs=2e-5)
    assert got["e_t_m"] == pytest.approx(want["e_t_m"], abs=1e-5)


def test_tampered_bundle_refused(bundle, tmp_path):
    import shutil

    t = tmp_path / "tampered"
    shutil.copytree(bundle / "bundle", t)
    data = bytearray((t / "model.onnx").read_bytes())
    data[len(data) // 2] ^= 0x01
    (t / "model.onnx").write_bytes(bytes(data))
    p = _run_board(t, bundle / "test" / "images" / "test", tmp_path / "x.csv")
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "sha256 does not match" in p.stderr
    assert not (tmp_path / "x.csv").exists()


def test_export_without_quantize_output_fails(tmp_path):
    rec = tmp_path / "r.yaml"
    rec.write_text(yaml.safe_dump({"output": str(tmp_path / "nothing")}))
    r = runner.invoke(app, ["export", "--recipe", str(rec), "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "run 'murso-edge quantize" in r.output
    assert not (tmp_path / "b").exists()


def test_unfused_residual_add_matches_hand_arithmetic():
    """QLinearAdd spelled as DQ, Add, Q computes round(((a - za) sa + (b - zb) sb) / sc) + zc, clamped (numpy here)."""
    from onnx import TensorProto, helper, numpy_helper

    from murso_edge.export.ort_optimize import pre_optimized_session, unfuse_qlinear_add

    sa, za, sb, zb, sc, zc = 0.05, 120, 0.03, 7, 0.07, 99
    consts = [
        numpy_helper.from_array(np.array(v, dtype=np.float32 if isinstance(v, float) else np.uint8), name)
        for name, v in (("sa", sa), ("za", za), ("sb", sb), ("zb", zb), ("sc", sc), ("zc", zc))
    ]
    node = helper.make_node(
        "QLinearAdd", ["a", "sa", "za", "b", "sb", "zb", "sc", "zc"], ["c"], name="res", domain="com.microsoft"
    )
    u8 = TensorProto.UINT8
    g = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("a", u8, [256]), helper.make_tensor_value_info("b", u8, [256])],
        [helper.make_tensor_value_info("c", u8, [256])],
        consts,
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])
    assert unfuse_qlinear_add(m) == 1
    assert [n.op_type for n in m.graph.node] == ["DequantizeLinear", "DequantizeLinear", "Add", "QuantizeLinear"]
    rng = np.random.default_rng(1)
    a, b = (rng.integers(0, 256, 256).astype(np.uint8) for _ in range(2))
    (c,) = pre_optimized_session(m).run(None, {"a": a, "b": b})
    fa = (a.astype(np.float32) - np.float32(za)) * np.float32(sa)
    fb = (b.astype(np.float32) - np.float32(zb)) * np.float32(sb)
    want = np.clip(np.rint((fa + fb) / np.float32(sc)) + zc, 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(c, want)


def test_inspect_points_from_the_fused_graph_to_the_qdq_model(bundle):
    r = runner.invoke(app, ["inspect", str(bundle / "bundle" / "model.onnx")])
    assert r.exit_code == 2 and "model.qdq.onnx" in r.output
    r = runner.invoke(app, ["inspect", str(bundle / "bundle" / "model.qdq.onnx"), "--target", "zu3eg"])
    assert r.exit_code == 0, r.output


def test_fp32_bundle_names_its_portable_model(bundle, tiny_int8, tmp_path):
    rec = tiny_int8["recipe"]
    r = runner.invoke(app, ["export", "--recipe", str(rec), "--out", str(tmp_path / "b32"), "--precision", "fp32"])
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "b32" / "manifest.json").read_text())
    assert man["precision"] == "fp32" and man["graph"]["portable_model"] == "model.float.onnx"
    assert set(man["files"]) == {"decoding.json", "model.onnx", "model.float.onnx", "preprocess.json", "run.py"}
    p = _run_board(tmp_path / "b32", bundle / "test" / "images" / "test", tmp_path / "s.csv")
    assert p.returncode == 0, p.stderr
    assert len((tmp_path / "s.csv").read_text().splitlines()) == 12


def test_hand_pruned_head_round_trip_torch_onnx_bundle(tiny_checkpoint, tmp_path):
    """Redundant bins deleted by hand: the model saves and reloads with its kept bins, the recipe's fp32 and int8
    candidates score in onnxruntime as the torch model does, and the bundle runtime gives the report's poses."""
    import dataclasses

    from murso_edge.model.checkpoint import load_checkpoint, save_checkpoint

    model, meta = load_checkpoint(tiny_checkpoint)
    keep = np.flatnonzero(~model.bins.redundant)
    # by hand, 4 bins (yaw, roll in {-180, -60, 60, 180}, pitch in {-90, -30, 30, 90}): yaw and roll 180 repeat -180;
    # at pitch +-30 that leaves 3 x 3 each, at pitch +-90 (gimbal lock) only yaw -180 with 3 rolls: 18 + 6 = 24
    assert keep.size == 24
    with torch.no_grad():
        lin = model.ori[1]
        new = torch.nn.Linear(lin.in_features, keep.size)
        new.weight.copy_(lin.weight[torch.from_numpy(keep)])
        new.bias.copy_(lin.bias[torch.from_numpy(keep)])
        model.ori[1] = new
    model.set_config(dataclasses.replace(model.config, kept_bins=tuple(int(i) for i in keep)))
    save_checkpoint(model, meta, tmp_path / "pruned.pt")
    again, meta2 = load_checkpoint(tmp_path / "pruned.pt")
    assert again.config.kept_bins == tuple(int(i) for i in keep) and again.ori[1].out_features == keep.size
    x = torch.randn(2, 3, 40, 64)
    for a, b in zip(model.eval()(x), again(x)):
        assert torch.equal(a, b)

    cal = tmp_path / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    rec = tmp_path / "r.yaml"
    rec.write_text(
        yaml.safe_dump(
            {
                "format_version": 2,
                "model": {"path": str(tmp_path / "pruned.pt")},
                "eval": {"n": 12},
                "calibration": str(cal),
                "stages": [{"kind": "fold_bn"}, {"kind": "ptq"}],
                "latency": {"runs": 30, "warmup": 0},
                "output": str(tmp_path / "out"),
            }
        )
    )
    r = runner.invoke(app, ["quantize", "--recipe", str(rec)])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["candidates"]["fp32"]["metrics"]["esa"] == pytest.approx(rep["baseline"]["esa"], rel=1e-5)
    r = runner.invoke(app, ["export", "--report", str(tmp_path / "out" / "report.json"), "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    dec = json.loads((tmp_path / "b" / "decoding.json").read_text())
    assert dec["bin_grid_indices"] == keep.tolist() and len(dec["bin_quaternions"]) == keep.size
    _synth_test_images(tmp_path / "imgs", tiny_checkpoint)
    p = _run_board(tmp_path / "b", tmp_path / "imgs" / "images" / "test", tmp_path / "sub.csv")
    assert p.returncode == 0, p.stderr
    r = runner.invoke(
        app,
        [
            "score",
            "--submission",
            str(tmp_path / "sub.csv"),
            "--labels",
            str(tmp_path / "imgs" / "test.json"),
            "--json",
            str(tmp_path / "s.json"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "s.json").read_text())["esa"] == pytest.approx(rep["int8"]["esa"], rel=1e-4)
