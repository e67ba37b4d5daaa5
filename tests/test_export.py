"""Deploy bundle: in-graph decoding equals the toolkit's decoding, the board runtime reproduces the report's int8
ESA from image files without torch, and a tampered bundle is refused."""

import hashlib
import json
import os
import stat
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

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


def test_inspect_points_from_the_fused_graph_to_the_qdq_model(bundle, tmp_path):
    r = runner.invoke(app, ["inspect", str(bundle / "bundle" / "model.onnx")])
    assert r.exit_code == 2 and "model.qdq.onnx" in r.output and r.output.count("\n") == 1
    args = ["inspect", str(bundle / "bundle" / "model.qdq.onnx"), "--target", "zu3eg", "--json", str(tmp_path / "a")]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    a = json.loads((tmp_path / "a").read_text())
    assert a["quantized"] and a["input_shape"] == [1, 3, 40, 64]
    # the stem by hand: MobileNetV2's first conv, 3x3, stride 2, 3 input channels -> 20 x 32 outputs per channel
    stem = next(x for x in a["layers"] if x["op"] == "Conv")
    assert stem["out_shape"][2:] == [20, 32] and stem["macs"] == 20 * 32 * stem["out_shape"][1] * 3 * 3 * 3
    # the latency line from the profile's own numbers: MACs / (int8 GMAC/s at its clock)
    prof = yaml.safe_load((Path(__file__).resolve().parents[1] / "recipes" / "targets" / "zu3eg.yaml").read_text())
    rate = prof["throughput"]["int8_gmacs"] * prof["clock_mhz"] / prof["throughput"]["reference_clock_mhz"]
    assert "ESTIMATED latency on zu3eg" in r.output and f"{a['macs'] / (rate * 1e9) * 1e3:.1f} ms" in r.output
    assert sum(x["macs"] for x in a["layers"]) == a["macs"] and sum(x["params"] for x in a["layers"]) == a["params"]


def test_board_package_is_a_leaf():
    """murso_edge.board imports the standard library, numpy, onnxruntime, opencv and cryptography, never the rest
    of murso_edge (it is copied into bundles and runs where murso_edge is not installed); checked on the source."""
    import ast

    import murso_edge.board

    allowed = set(sys.stdlib_module_names) | {"numpy", "onnxruntime", "cv2", "cryptography"}
    pkg = Path(murso_edge.board.__file__).parent
    files = sorted(pkg.glob("*.py"))
    assert {f.name for f in files} >= {"__init__.py", "runtime.py"}
    for f in files:
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                assert node.level <= 1, (f.name, node.module)  # '..' would reach the rest of murso_edge
                names = [node.module or ""] if node.level == 0 else []
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                assert name.startswith("murso_edge.board") or (top != "murso_edge" and top in allowed), (f.name, name)
        # 'from __future__' would be looked up on sys.path before the isolation runs: a dropped __future__.py
        assert not any(isinstance(n, ast.ImportFrom) and n.module == "__future__" for n in tree.body), f.name
    body = ast.parse((pkg / "runtime.py").read_text()).body
    first_imports = [n for n in body if isinstance(n, (ast.Import, ast.ImportFrom))][:2]
    assert [a.name for n in first_imports for a in n.names] == ["sys", "os"]  # then the sys.path clean-up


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


# ------------------------------------------------------------------------------------ signatures and bundle trust

try:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519
except ImportError:  # the 'sign' extra is not installed: the tests that sign skip (importorskip below)
    serialization = ed25519 = None

# independent of the runtime's constants: the context line the signature covers, written out here
SIGNED_CONTEXT = b"murso-edge bundle digest, ed25519 v2\n"


def _raw_sha256(pub_pem: bytes) -> str:
    key = serialization.load_pem_public_key(pub_pem)
    raw = key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()


def _digest_of(man: dict) -> str:
    """The bundle digest recomputed here: sha256 of the manifest's canonical JSON without digest and signature."""
    body = {k: v for k, v in man.items() if k not in ("bundle_digest", "signature")}
    return "sha256:" + hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _reseal(b, changed=()):
    """What a tamperer with write access does: rehash the changed files and recompute the digest (keeps signature)."""
    man = json.loads((b / "manifest.json").read_text())
    for name in changed:
        data = (b / name).read_bytes()
        man["files"][name] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    man["bundle_digest"] = _digest_of(man)
    (b / "manifest.json").write_text(json.dumps(man))
    return man


def _board(script, *args, cwd=None, pre="pass", env=None, flags=()):
    """run.py in a subprocess; ``pre`` runs first (block a package), torch is blocked: a board has none."""
    code = (
        f"import sys, runpy; sys.modules['torch'] = None; {pre}; sys.argv = sys.argv[1:]; "
        "runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    cmd = [sys.executable, *flags, "-c", code, str(script), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env)


def _inproc(capsys, bundle_dir, *args):
    """The same runtime in this process (fast): for checks that do not depend on how Python started run.py."""
    from types import SimpleNamespace

    from murso_edge.board import runtime

    code = runtime.main(["--bundle", str(bundle_dir), *map(str, args)])
    cap = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=cap.out, stderr=cap.err)


def _one_line(p, want_code=2) -> str:
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == want_code and len(lines) == 1 and lines[0].startswith("run.py: error:"), p.stderr
    return lines[0]


@pytest.fixture(scope="module")
def signed(bundle):
    """A key pair from keygen and the same run exported again, signed with it (export --sign-key)."""
    pytest.importorskip("cryptography")
    keys = bundle / "keys"
    keys.mkdir()
    r = runner.invoke(app, ["keygen", "--out", str(keys / "k")])
    assert r.exit_code == 0, r.output
    rec = bundle / "int8" / "report.json"
    r = runner.invoke(
        app, ["export", "--report", str(rec), "--out", str(bundle / "signed"), "--sign-key", str(keys / "k")]
    )
    assert r.exit_code == 0, r.output
    return {
        "dir": bundle / "signed",
        "key": keys / "k",
        "pub": keys / "k.pub",
        "images": bundle / "test" / "images" / "test",
    }


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst, symlinks=False)
    return dst


def test_keygen_writes_a_0600_private_key_and_its_public_key_and_never_overwrites(tmp_path):
    pytest.importorskip("cryptography")
    key = tmp_path / "k"
    r = runner.invoke(app, ["keygen", "--out", str(key)])
    assert r.exit_code == 0, r.output
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    priv = serialization.load_pem_private_key(key.read_bytes(), password=None)
    pub = serialization.load_pem_public_key((tmp_path / "k.pub").read_bytes())
    assert isinstance(priv, ed25519.Ed25519PrivateKey) and isinstance(pub, ed25519.Ed25519PublicKey)
    raw = serialization.Encoding.Raw, serialization.PublicFormat.Raw
    assert priv.public_key().public_bytes(*raw) == pub.public_bytes(*raw)  # the .pub is this key's public half
    assert _raw_sha256((tmp_path / "k.pub").read_bytes())[:16] in r.output
    before = key.read_bytes(), (tmp_path / "k.pub").read_bytes()
    r = runner.invoke(app, ["keygen", "--out", str(key)])
    assert r.exit_code == 2 and "never overwritten" in r.output and r.output.count("\n") == 1
    assert (key.read_bytes(), (tmp_path / "k.pub").read_bytes()) == before
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    (tmp_path / "j.pub").write_text("a public key somebody provisioned")
    r = runner.invoke(app, ["keygen", "--out", str(tmp_path / "j")])  # only KEY.pub is there: still refused
    assert r.exit_code == 2 and "j.pub: exists" in r.output and not (tmp_path / "j").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["j.pub", "k", "k.pub"]  # no temp file left


def test_export_signs_the_digest_with_ed25519(signed):
    man = json.loads((signed["dir"] / "manifest.json").read_text())
    assert man["format_version"] == 2 and set(man["signature"]) == {"algorithm", "public_key_sha256", "value"}
    assert man["signature"]["algorithm"] == "ed25519"
    assert man["signature"]["public_key_sha256"] == _raw_sha256(signed["pub"].read_bytes())
    assert man["bundle_digest"] == _digest_of(man)
    # checked here with cryptography alone, not with the runtime's code
    pub = serialization.load_pem_public_key(signed["pub"].read_bytes())
    pub.verify(bytes.fromhex(man["signature"]["value"]), SIGNED_CONTEXT + man["bundle_digest"].encode())
    for name, f in man["files"].items():
        assert hashlib.sha256((signed["dir"] / name).read_bytes()).hexdigest() == f["sha256"]


def test_trusted_run_verifies_with_the_public_key_and_matches_the_unsigned_run(signed, bundle, tmp_path):
    p = _board(signed["dir"] / "run.py", "--verify-only", "--trust", signed["pub"])
    assert p.returncode == 0 and "signature valid" in p.stdout and "no others" in p.stdout, p.stderr
    p = _board(
        signed["dir"] / "run.py", "--trust", signed["pub"], "--images", signed["images"], "--out", tmp_path / "s.csv"
    )
    assert p.returncode == 0 and "(signature valid)" in p.stdout, p.stderr
    q = _run_board(bundle / "bundle", signed["images"], tmp_path / "u.csv")
    assert q.returncode == 0, q.stderr
    rows = (tmp_path / "s.csv").read_text().splitlines()
    assert len(rows) == 12 and rows == (tmp_path / "u.csv").read_text().splitlines()


@pytest.mark.parametrize(
    "case",
    ["missing", "garbage", "public key", "legacy hmac key", "rsa key", "folder"],
)
def test_export_bad_sign_key_is_one_line_before_anything_is_built(tmp_path, case):
    pytest.importorskip("cryptography")
    key = tmp_path / "k"
    if case == "garbage":
        key.write_text("-----BEGIN PRIVATE KEY-----\nnot base64 at all\n-----END PRIVATE KEY-----\n")
    elif case == "public key":
        assert runner.invoke(app, ["keygen", "--out", str(tmp_path / "x")]).exit_code == 0
        key = tmp_path / "x.pub"
    elif case == "legacy hmac key":
        key.write_text("ab" * 32 + "\n")
    elif case == "folder":
        key.mkdir()
    elif case == "rsa key":
        from cryptography.hazmat.primitives.asymmetric import rsa

        pem = rsa.generate_private_key(public_exponent=65537, key_size=1024).private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        key.write_bytes(pem)
    want = {
        "missing": "signing key not found",
        "garbage": "not an Ed25519 private key",
        "public key": "a public key; signing needs the private key",
        "legacy hmac key": "an HMAC key of the old 'run.py --new-key'",
        "rsa key": "not an Ed25519 private key",
        "folder": "a folder, not a signing key file",
    }[case]
    # the report does not exist either: the key is read first, so its error is the one reported
    args = ["export", "--report", str(tmp_path / "none" / "report.json"), "--out", str(tmp_path / "b")]
    r = runner.invoke(app, [*args, "--sign-key", str(key)])
    assert r.exit_code == 2 and want in r.output and str(key) in r.output and r.output.count("\n") == 1, r.output
    assert not (tmp_path / "b").exists()


def test_trust_refuses_unsigned_other_key_tampered_and_hmac_bundles(signed, bundle, tmp_path, capsys):
    import hmac

    pub, images = signed["pub"], signed["images"]

    def refused(b, *extra):
        return _one_line(_inproc(capsys, b, "--verify-only", "--trust", pub, *extra))

    assert "the bundle is not signed" in refused(bundle / "bundle")
    other = _copy(signed["dir"], tmp_path / "other")
    assert runner.invoke(app, ["keygen", "--out", str(tmp_path / "o")]).exit_code == 0
    r = runner.invoke(app, ["sign", "--bundle", str(other), "--key", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert "not with the trusted key" in refused(other)
    bad_sig = _copy(signed["dir"], tmp_path / "badsig")
    man = json.loads((bad_sig / "manifest.json").read_text())
    v = man["signature"]["value"]
    man["signature"]["value"] = ("1" if v[0] == "0" else "0") + v[1:]
    (bad_sig / "manifest.json").write_text(json.dumps(man))
    assert "signature does not match the bundle digest" in refused(bad_sig)
    # a changed file with its hash and the digest rewritten: the hashes agree, only the signature catches it
    edited = _copy(signed["dir"], tmp_path / "edited")
    dec = json.loads((edited / "decoding.json").read_text())
    dec["bins"] = 5
    (edited / "decoding.json").write_text(json.dumps(dec))
    _reseal(edited, ["decoding.json"])
    assert _inproc(capsys, edited, "--verify-only").returncode == 0  # hashes alone cannot tell
    assert "signature does not match the bundle digest" in refused(edited)
    p = _inproc(capsys, edited, "--trust", pub, "--images", images, "--out", tmp_path / "e.csv")
    assert "signature does not match" in _one_line(p) and not (tmp_path / "e.csv").exists()
    # a bundle of the HMAC era: refused with the way to re-sign it, which then works
    legacy = _copy(bundle / "bundle", tmp_path / "legacy")
    man = json.loads((legacy / "manifest.json").read_text())
    hkey = bytes(range(32))
    value = hmac.new(hkey, b"murso-edge bundle digest v1\n" + man["bundle_digest"].encode(), hashlib.sha256).hexdigest()
    man["signature"] = {"alg": "hmac-sha256", "key_id": "0123456789abcdef", "value": value}
    (legacy / "manifest.json").write_text(json.dumps(man))
    line = refused(legacy)
    assert "HMAC-SHA256" in line and "murso-edge sign --bundle" in line and "murso-edge keygen" in line
    r = runner.invoke(app, ["sign", "--bundle", str(legacy), "--key", str(signed["key"])])
    assert r.exit_code == 0 and man["bundle_digest"] in r.output, r.output
    p = _inproc(capsys, legacy, "--verify-only", "--trust", pub)
    assert p.returncode == 0 and "signature valid" in p.stdout, p.stderr
    # the board is given the private key by mistake: refused, the board needs only the public one
    p = _inproc(capsys, signed["dir"], "--verify-only", "--trust", signed["key"])
    assert "a private key; the board needs only the public key" in _one_line(p)


def test_trust_without_cryptography_is_one_line_and_plain_runs_do_not_need_it(signed, tmp_path):
    block = "sys.modules['cryptography'] = None"
    p = _board(signed["dir"] / "run.py", "--verify-only", "--trust", signed["pub"], pre=block)
    assert "needs the Python package 'cryptography'" in _one_line(p)
    p = _board(signed["dir"] / "run.py", "--images", signed["images"], "--out", tmp_path / "s.csv", pre=block)
    assert p.returncode == 0 and len((tmp_path / "s.csv").read_text().splitlines()) == 12, p.stderr


DROPPED = ("cv2.py", "numpy.py", "json.py", "__future__.py")


def test_dropped_code_is_refused_by_name_and_never_imported(signed, tmp_path):
    b = _copy(signed["dir"], tmp_path / "b")
    marker = tmp_path / "hijacked"
    for name in DROPPED:
        (b / name).write_text(f"open({str(marker)!r}, 'a').write({name!r} + '\\n')\n")
    for extra in (
        ["--trust", signed["pub"], "--images", signed["images"], "--out", tmp_path / "t.csv"],
        ["--verify-only"],
    ):
        line = _one_line(
            subprocess.run([sys.executable, str(b / "run.py"), *map(str, extra)], capture_output=True, text=True)
        )
        assert all(name in line for name in DROPPED) and "not listed in the manifest" in line
    r = runner.invoke(app, ["sign", "--bundle", str(b), "--key", str(signed["key"])])  # nor signs them in
    assert r.exit_code == 2 and "cv2.py" in r.output and "not listed in the manifest" in r.output
    # unsigned run, the plain invocation, even from inside the bundle folder: runs, and imports none of them
    p = subprocess.run(
        [sys.executable, "run.py", "--images", str(signed["images"]), "--out", str(tmp_path / "u.csv")],
        capture_output=True,
        text=True,
        cwd=b,
    )
    assert p.returncode == 0, p.stderr
    assert not marker.exists() and len((tmp_path / "u.csv").read_text().splitlines()) == 12
    assert sorted(p.name for p in b.iterdir()) == sorted(
        [*json.loads((b / "manifest.json").read_text())["files"], "manifest.json", *DROPPED]
    )  # no __pycache__
    assert not (tmp_path / "t.csv").exists()


def test_out_never_replaces_the_trusted_key_or_the_script(signed, tmp_path, capsys):
    b = _copy(signed["dir"], tmp_path / "b")
    keys = tmp_path / "keys"
    keys.mkdir()
    pub = keys / "board.pub"
    pub.write_bytes(signed["pub"].read_bytes())
    pub.chmod(0o600)
    (keys / "sub").mkdir()
    (tmp_path / "link.pub").symlink_to(pub)
    os.link(pub, tmp_path / "hard.pub")
    before = pub.read_bytes()
    cases = [
        (pub, "trusted key"),
        (tmp_path / "link.pub", "trusted key"),  # through a symbolic link
        (keys / "sub" / ".." / "board.pub", "trusted key"),  # through '..'
        (tmp_path / "hard.pub", "trusted key"),  # a hard link: the same inode
        (b / "run.py", "bundle file"),
        (b / "manifest.json", "bundle manifest"),
        (b / "new.csv", "lies inside the bundle folder"),
        (b / "sub" / "new.csv", "lies inside the bundle folder"),
    ]
    for out, want in cases:
        p = _inproc(capsys, b, "--trust", pub, "--images", signed["images"], "--out", out)
        line = _one_line(p)
        assert want in line, (out, line)
    p = _inproc(capsys, b, "--trust", pub, "--images", signed["images"], "--out", tmp_path / "s.csv", "--timing", pub)
    assert "--timing would overwrite the input trusted key" in _one_line(p)
    assert pub.read_bytes() == before and stat.S_IMODE(pub.stat().st_mode) == 0o600
    assert sorted(p.name for p in b.iterdir()) == sorted(p.name for p in signed["dir"].iterdir())
    # the trusted copy run from elsewhere protects its own file too
    trusted = tmp_path / "opt" / "run.py"
    trusted.parent.mkdir()
    trusted.write_bytes((b / "run.py").read_bytes())
    p = _board(trusted, "--bundle", b, "--images", signed["images"], "--out", trusted)
    assert "script (this run.py)" in _one_line(p) and trusted.read_bytes() == (b / "run.py").read_bytes()


def test_trusted_copy_runs_a_pil_resize_bundle_without_murso_edge(signed, tmp_path):
    """A bundle fed the authors' way (pil_resize.py), signed, run by a trusted copy of run.py on a Python where
    murso_edge cannot be imported; its poses are the ones computed here from Pillow-exact resizing."""
    import shutil

    import cv2
    import numpy as np

    from murso_edge.data.pil_resize import pil_resize

    b = _copy(signed["dir"], tmp_path / "pil")
    pre = json.loads((b / "preprocess.json").read_text())
    pre["resize_method"] = "pil_bilinear"
    (b / "preprocess.json").write_text(json.dumps(pre))
    shutil.copyfile(Path(pil_resize.__code__.co_filename), b / "pil_resize.py")
    _reseal(b, ["preprocess.json", "pil_resize.py"])
    r = runner.invoke(app, ["sign", "--bundle", str(b), "--key", str(signed["key"])])
    assert r.exit_code == 0, r.output
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(7)
    frames = [rng.integers(0, 256, (75, 130), dtype=np.uint8) for _ in range(3)]  # not the input size: resized
    for i, f in enumerate(frames):
        cv2.imwrite(str(imgs / f"f{i}.png"), f)
    trusted = tmp_path / "opt" / "run.py"
    trusted.parent.mkdir()
    trusted.write_bytes((b / "run.py").read_bytes())
    site = str(Path(np.__file__).resolve().parents[1])  # numpy, onnxruntime, cv2 and cryptography live here
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PYTHONPATH": site}
    # -S: site-packages' .pth files (the editable install of murso_edge) are not processed; numpy & co. still are
    probe = subprocess.run(
        [
            sys.executable,
            "-S",
            "-c",
            "import importlib.util as u; print(u.find_spec('murso_edge'), u.find_spec('numpy') is not None)",
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert probe.stdout.split() == ["None", "True"], probe
    cmd = [sys.executable, "-S", str(trusted), "--bundle", str(b), "--trust", str(signed["pub"])]
    p = subprocess.run(
        [*cmd, "--images", str(imgs), "--out", str(tmp_path / "s.csv")],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert p.returncode == 0 and "signature valid" in p.stdout, p.stderr
    # the reference: Pillow-exact resize (the toolkit's copy), x / 255, normalise, the bundle's model unoptimised
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(str(b / "model.onnx"), opts, providers=["CPUExecutionProvider"])
    mean, std = (np.asarray(pre[k], np.float32)[:, None, None] for k in ("mean", "std"))
    rows = [ln.split(",") for ln in (tmp_path / "s.csv").read_text().splitlines()]
    area = []
    for i, f in enumerate(frames):
        x = np.repeat((pil_resize(f, (pre["input_width"], pre["input_height"])).astype(np.float32) / 255)[None], 3, 0)
        t, q = sess.run(["position", "quaternion"], {"image": ((x - mean) / std)[None]})
        assert rows[i][0] == f"f{i}.png"
        np.testing.assert_allclose([float(v) for v in rows[i][1:5]], q[0], atol=1e-7)
        np.testing.assert_allclose([float(v) for v in rows[i][5:]], t[0], atol=1e-5)
        a = cv2.resize(f, (pre["input_width"], pre["input_height"]), interpolation=cv2.INTER_AREA)
        area.append(np.abs(a.astype(int) - pil_resize(f, (pre["input_width"], pre["input_height"])).astype(int)).max())
    assert max(area) > 0  # the two resizes differ on these frames: the test would see the wrong one


# ------------------------------------------------------------------------------------------------ bounded images


def _png(width: int, height: int, rows: Iterable[bytes] | None = None) -> bytes:
    """A PNG (8-bit grey) whose IHDR declares width x height; ``rows`` (filter byte + pixels each) are streamed
    through zlib into the IDAT, so a real decompression bomb is built without holding its pixels; without rows a
    tiny IDAT follows, which no decoder can expand to the declared size."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    if rows is None:
        idat = zlib.compress(b"\x00")
    else:
        z = zlib.compressobj(9)
        idat = b"".join(z.compress(r) for r in rows) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _images_with(bundle, tmp_path, name: str, data: bytes) -> Path:
    """The 12 evaluation images and one more, sorted last, so the run has scored the others when it meets it."""
    import shutil

    imgs = tmp_path / "imgs"
    shutil.copytree(bundle / "test" / "images" / "test", imgs)
    (imgs / name).write_bytes(data)
    return imgs


def _encoded(ext: str, w: int, h: int) -> bytes:
    import cv2

    return cv2.imencode(ext, np.random.default_rng(w * h).integers(0, 256, (h, w), dtype=np.uint8))[1].tobytes()


@pytest.mark.parametrize(
    ("name", "data", "want"),
    [
        ("zz.png", _png(20000, 20000), "PNG image of 20000 x 20000 = 400000000 pixels, more than the 16777216"),
        ("zz.png", _encoded(".png", 1, 1), "PNG image of 1 x 1 pixels, a side below the minimum of 16"),
        ("zz.jpg", _encoded(".jpg", 200, 15), "JPEG image of 200 x 15 pixels, a side below the minimum of 16"),
        ("zz.tif", _encoded(".tif", 64, 40), "not a readable image (not a JPEG, PNG or BMP file)"),
    ],
    ids=["20000x20000", "1x1", "200x15", "tiff"],
)
def test_board_refuses_an_image_outside_the_limits_before_decoding_it(
    bundle, tmp_path, capsys, monkeypatch, name, data, want
):
    """The toolkit's limits (docs/data.md), on the board: the run stops at the image, names it, writes nothing, and
    the decoder never sees it (the others in the folder were decoded before it)."""
    import cv2

    imgs = _images_with(bundle, tmp_path, name, data)
    decoded = []
    real = cv2.imdecode

    def imdecode(buf, flags):
        decoded.append(bytes(buf))
        return real(buf, flags)

    monkeypatch.setattr(cv2, "imdecode", imdecode)
    p = _inproc(capsys, bundle / "bundle", "--images", imgs, "--out", tmp_path / "s.csv")
    line = _one_line(p)
    assert str(imgs / name) in line and want in line, line
    assert len(decoded) == 12 and data not in decoded
    assert not (tmp_path / "s.csv").exists()


def test_board_scores_an_image_at_the_smallest_side(bundle, tmp_path, capsys):
    imgs = _images_with(bundle, tmp_path, "zz.png", _encoded(".png", 16, 16))
    p = _inproc(capsys, bundle / "bundle", "--images", imgs, "--out", tmp_path / "s.csv")
    assert p.returncode == 0, p.stderr
    assert [r.split(",")[0] for r in (tmp_path / "s.csv").read_text().splitlines()][-1] == "zz.png"
    assert len((tmp_path / "s.csv").read_text().splitlines()) == 13


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="peak memory read from Linux's /proc")
def test_board_decompression_bomb_is_refused_without_the_memory(bundle, tmp_path):
    """A real bomb: a 62 KB PNG that decodes to 8000 x 8000 (64 MB grey, 3.8x the pixel limit). run.py (a
    subprocess, torch blocked) refuses it by its header: its peak memory is that of the same run without it."""
    bomb = _png(8000, 8000, (b"\x00" * 8001 for _ in range(8000)))
    assert len(bomb) < 100_000
    imgs = _images_with(bundle, tmp_path, "zz_bomb.png", bomb)
    rss = tmp_path / "rss"
    # VmHWM, this process's peak resident memory (ru_maxrss would carry pytest's own peak over fork and exec)
    hwm = "[ln for ln in open('/proc/self/status') if ln.startswith('VmHWM')][0].split()[1]"
    code = (
        "import atexit, sys, runpy; sys.modules['torch'] = None; "
        f"atexit.register(lambda: open({str(rss)!r}, 'w').write({hwm})); "
        "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    peaks, runs = {}, {}
    for case, folder in (("bomb", imgs), ("clean", bundle / "test" / "images" / "test")):
        run = [sys.executable, "-c", code, str(bundle / "bundle" / "run.py"), "--images", str(folder)]
        runs[case] = subprocess.run([*run, "--out", str(tmp_path / f"{case}.csv")], capture_output=True, text=True)
        peaks[case] = int(rss.read_text()) * 1024  # kB
    assert runs["clean"].returncode == 0, runs["clean"].stderr
    line = _one_line(runs["bomb"])
    assert "zz_bomb.png: PNG image of 8000 x 8000 = 64000000 pixels" in line, line
    assert not (tmp_path / "bomb.csv").exists() and len((tmp_path / "clean.csv").read_text().splitlines()) == 12
    assert peaks["bomb"] - peaks["clean"] < 16 << 20, peaks  # decoding it would add 64 MB
