"""Issue 26: bits below 8 in the artifact (QCDQ), counted packed, searched by sensitivity, exported to QONNX.

References are independent of the code under test: onnxruntime and qonnx's executor against the torch
fake-quantized graph, byte counts recomputed from the weight tensors with numpy, the greedy choice against an
exhaustive search, the block-cached sensitivity against plain full forwards.
"""

from __future__ import annotations

import itertools
import math
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pydantic
import pytest
import torch

from murso_edge.budget.graph import analyse
from murso_edge.errors import UserError
from murso_edge.export.onnx_index import GraphIndex
from murso_edge.mixed.select import greedy, layer_bytes
from murso_edge.precision import Precision
from murso_edge.qat.prepare import calibrate, freeze_observers, prepare_qat_model
from murso_edge.qat.qcdq import export_qcdq
from murso_edge.qat.scheme import QatScheme

sys.path.insert(0, str(Path(__file__).parent))
from test_qat import H, W, _batches, _meta, _tiny_model  # noqa: E402

WEIGHT_BITS = {"features.1.*": 2, "features.5.*": 3, "ori.*": 4}
INPUT_BITS = {"features.5.conv.0.0": 4, "pos.0": 4}


def _scheme(activations: str, learn: str = "off") -> QatScheme:
    return QatScheme(weights="per_channel", activations=activations, weight_bits=WEIGHT_BITS, input_bits=INPUT_BITS,
                     learn_scales=learn)  # fmt: skip


def _move_learned_scales(prepared) -> int:
    """A few Adam steps on the learned log2 scales alone (an output-matching loss), so the artifact must carry
    scales that no observer computed; returns how many per-channel weight quantizers moved."""
    from murso_edge.qat.learned import SCALE_PARAM, LearnedScaleFakeQuantize

    params = [p for n, p in prepared.named_parameters() if n.endswith(SCALE_PARAM)]
    opt = torch.optim.Adam(params, lr=0.05)
    x = torch.from_numpy(_batches(1, seed=9, bs=4)[0])
    target = torch.randn(4, 8, generator=torch.Generator().manual_seed(0))
    for _ in range(5):
        pos, ori = prepared(x)
        loss = (ori[:, :8] - target).pow(2).mean() + pos.pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    fqs = [m for m in prepared.modules() if isinstance(m, LearnedScaleFakeQuantize) and m.is_per_channel]
    return sum(bool((m.scale != m.start_scale).any()) for m in fqs)


@pytest.fixture(scope="module", params=["int8", "uint8", "int8-learned"])
def mixed_artifact(request, tmp_path_factory):
    """The tiny model with 2-, 3- and 4-bit weights and two 4-bit inputs: prepared, calibrated, frozen, exported;
    ``int8-learned``: every scale learned (per-channel weights too) and moved by a few steps before the freeze."""
    torch.manual_seed(0)
    activations, _, learned = request.param.partition("-")
    scheme = _scheme(activations, "all" if learned else "off")
    prepared, quantizer = prepare_qat_model(_tiny_model(), scheme, (H, W))
    calibrate(prepared, _batches(2))
    if learned:
        assert _move_learned_scales(prepared) > 0
    freeze_observers(prepared)
    path = tmp_path_factory.mktemp(request.param) / "model_mixed.onnx"
    proto = export_qcdq(prepared, scheme, quantizer.quantized, _meta(), path)
    return {"scheme": scheme, "prepared": prepared, "quantizer": quantizer, "path": path, "proto": proto,
            "activations": activations}  # fmt: skip


def _clip_ranges(proto: onnx.ModelProto) -> dict[str, tuple[int, int]]:
    """Consumer Conv/Gemm name -> (lo, hi) of each Clip between a QuantizeLinear and a DequantizeLinear."""
    idx = GraphIndex(proto.graph)
    out = {}
    for clip in (n for n in proto.graph.node if n.op_type == "Clip"):
        q = idx.producer.get(clip.input[0])
        if q is None or q.op_type != "QuantizeLinear":
            continue
        (dq,) = idx.users(clip.output[0])
        assert dq.op_type == "DequantizeLinear"
        for layer in idx.users(dq.output[0]):
            slot = "w" if list(layer.input).index(dq.output[0]) == 1 else "x"
            out[f"{layer.name}:{slot}"] = (int(idx.const(clip.input[1])), int(idx.const(clip.input[2])))
    return out


def test_artifact_carries_the_narrow_ranges_as_clips(mixed_artifact):
    ranges = _clip_ranges(mixed_artifact["proto"])
    stem = "/features/features.1/conv/conv.0/conv.0.0/Conv"
    assert ranges[f"{stem}:w"] == (-1, 1)  # 2 bits: ternary
    assert ranges["/features/features.5/conv/conv.2/Conv:w"] == (-3, 3)
    assert ranges["/ori/ori.1/Gemm:w"] == (-7, 7)
    want_x = (0, 15) if mixed_artifact["activations"] == "uint8" else (-8, 7)
    assert ranges["/features/features.5/conv/conv.0/conv.0.0/Conv:x"] == want_x
    assert ranges["/pos/pos.0/Gemm:x"] == want_x
    weight_clips = {k for k in ranges if k.endswith(":w")}
    assert len(weight_clips) == 6 and not any("features.2" in k for k in ranges)  # 8-bit layers stay plain QDQ


def test_onnxruntime_equals_torch_fake_quant_pose_by_pose(mixed_artifact):
    """The QCDQ artifact is an exact simulation: onnxruntime and the fake-quantized torch graph compute the same
    integers, so outputs agree to float32 rounding of the dequantized sums (atol 1e-5 on logits of order 1, the
    bound test_qat uses for 8 bits; measured: 3e-11 on positions, 2e-9 on logits)."""
    x = _batches(1, seed=5, bs=6)[0]
    with torch.no_grad():
        f_pos, f_ori = mixed_artifact["prepared"](torch.from_numpy(x))
    o_pos, o_ori = ort.InferenceSession(str(mixed_artifact["path"]), providers=["CPUExecutionProvider"]).run(
        ["pos", "ori"], {"image": x}
    )
    np.testing.assert_allclose(o_pos, f_pos.numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(o_ori, f_ori.numpy(), rtol=0, atol=1e-5)
    # the 4-bit input really has at most 16 levels in onnxruntime: expose it as an output and count them
    proto = onnx.ModelProto.FromString(mixed_artifact["proto"].SerializeToString())
    idx = GraphIndex(proto.graph)
    conv = next(n for n in proto.graph.node if n.name == "/features/features.5/conv/conv.0/conv.0.0/Conv")
    proto.graph.output.append(onnx.helper.make_tensor_value_info(conv.input[0], onnx.TensorProto.FLOAT, None))
    levels = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"]).run(
        [conv.input[0]], {"image": x * 3}
    )[0]
    assert 2 < len(np.unique(levels)) <= 16
    assert idx.producer[conv.input[0]].op_type == "DequantizeLinear"


def test_packed_parameter_bytes_count_real_bit_widths(mixed_artifact):
    """The gate's analysis counts a QCDQ weight at ceil(n * bits / 8) bytes: recomputed here from the torch
    weight's size; stored (file) bytes add the int8 zero points and the bias's scale and zero point."""
    rep = analyse(mixed_artifact["proto"])
    layers = {x.module: x for x in rep.layers}
    mods = dict(_tiny_model().named_modules())
    for path, bits in (("features.1.conv.0.0", 2), ("features.5.conv.2", 3), ("ori.1", 4), ("features.2.conv.2", 8)):
        w = mods[path].weight
        c = w.shape[0]
        packed = math.ceil(w.numel() * bits / 8) + c * 4 + c * 4  # weights, fp32 scale, int32 bias
        assert layers[path].param_bytes_packed == packed == layer_bytes(w.numel(), c, bits), path
        assert layers[path].param_bytes == packed + c * 1 + c * (4 + 4), path  # + zero point, bias scale and zp


@pytest.mark.slow  # qonnx executes node by node in Python: ~15 s an image on 2 shared cores
def test_qonnx_reads_the_bits_and_executes_with_the_same_poses(mixed_artifact, tmp_path):
    pytest.importorskip("qonnx", reason="the qonnx package is not installed (pip install 'murso-edge[fpga]')")
    from murso_edge.export.backends.qonnx import QONNX_FILE, execute_qonnx, write_qonnx

    if mixed_artifact["activations"] == "uint8":  # asymmetric activations: refused, zero point named
        with pytest.raises(UserError, match="field 'zero_point'"):
            write_qonnx(mixed_artifact["path"], tmp_path)
        assert not (tmp_path / QONNX_FILE).exists()
        return
    files = write_qonnx(mixed_artifact["path"], tmp_path)
    model = onnx.load(str(tmp_path / QONNX_FILE))
    inits = {i.name: onnx.numpy_helper.to_array(i) for i in model.graph.initializer}
    bits = sorted({int(inits[n.input[3]]) for n in model.graph.node if n.op_type == "Quant"})
    assert bits == [2, 3, 4, 7, 8, 32]  # weights 2/3/4/8, activations 4/8 (7 unsigned after a ReLU6), int32 biases
    assert not any(n.op_type in ("QuantizeLinear", "DequantizeLinear") for n in model.graph.node)
    x = _batches(1, seed=7, bs=1)[0]
    got = execute_qonnx(tmp_path / QONNX_FILE, x)
    want = ort.InferenceSession(str(mixed_artifact["path"]), providers=["CPUExecutionProvider"]).run(
        ["pos", "ori"], {"image": x}
    )
    np.testing.assert_allclose(got["pos"], want[0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["ori"], want[1], rtol=0, atol=1e-5)
    import json

    check = json.loads((tmp_path / files[1]).read_text())
    assert not any("zero point" in v for v in check["violations"])
    # the FINN-ready rewrite (tests/test_finn_ready.py): the pool and the ReLU6 Clips are gone, nothing is left
    assert check["violations"] == [] and check["rewrites"]["reduce_mean_to_global_average_pool"]
    assert not any(n.op_type in ("ReduceMean", "Clip") for n in model.graph.node)


def test_bram18_rules():
    from murso_edge.export.backends.qonnx import bram18

    assert bram18(16384, 1) == 1 and bram18(16385, 1) == 2
    assert bram18(4096, 3) == 1  # 3 bits fit the 4x4096 shape
    assert bram18(4097, 4) == 2
    assert bram18(512, 36) == 1 and bram18(1000, 8) == 1  # 9x2048
    assert bram18(288, 2, pe=4, simd=8) == 2  # 64 bits wide: two 36-wide blocks, 9 deep


def test_scheme_refuses_bits_outside_the_set_and_patterns_that_match_nothing():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=r"weight_bits\.features\.\*: 5 bits is not one of \[2, 3, 4, 8\]"):
        QatScheme(weight_bits={"features.*": 5})
    with pytest.raises(ValidationError, match=r"input_bits\.pos\.0: 2 bits"):
        QatScheme(input_bits={"pos.0": 2})
    with pytest.raises(UserError, match=r"scheme\.weight_bits: pattern 'head\.\*' matches no"):
        prepare_qat_model(_tiny_model(), QatScheme(weight_bits={"head.*": 3}), (H, W))


def test_precision_records_per_layer_bits():
    p = Precision(8, 8, layers=(("features.1.*", 2), ("ori.1", 4)), input_layers=(("pos.0", 4),))
    assert p.label == "mixed"
    rec = p.record()
    assert rec["layers"] == {"features.1.*": 2, "ori.1": 4} and rec["input_layers"] == {"pos.0": 4}
    assert Precision.from_record(rec) == p
    assert Precision(8, 8, input_layers=(("pos.0", 4),)).label == "mixed"
    with pytest.raises(ValueError, match="input_layers"):
        Precision(8, None, input_layers=(("pos.0", 4),))


def test_greedy_meets_the_budget_at_the_least_predicted_cost():
    """Three layers, costs chosen so the cheapest-per-byte order differs from the cheapest-per-layer order;
    the greedy's result is checked against every assignment that fits (exhaustive), within one move's cost."""
    shapes = {"a": (10000, 10), "b": (40000, 10), "c": (1000, 10)}
    table = {("a", "weights", 4): 0.01, ("a", "weights", 3): 0.02, ("a", "weights", 2): 0.2,
             ("b", "weights", 4): 0.02, ("b", "weights", 3): 0.03, ("b", "weights", 2): 0.05,
             ("c", "weights", 4): 0.001, ("c", "weights", 3): 0.3, ("c", "weights", 2): 0.9}  # fmt: skip
    budget = 25000
    plan = greedy(shapes, table, [8, 4, 3, 2], budget, None)
    assert plan.param_bytes <= budget
    assert plan.param_bytes == sum(layer_bytes(n, c, plan.weight_bits.get(k, 8)) for k, (n, c) in shapes.items())

    def cost(assign):
        return sum(0.0 if b == 8 else table[(k, "weights", b)] for k, b in assign.items())

    fits = []
    for bits in itertools.product([8, 4, 3, 2], repeat=3):
        assign = dict(zip(shapes, bits, strict=True))
        if sum(layer_bytes(n, c, assign[k]) for k, (n, c) in shapes.items()) <= budget:
            fits.append(cost(assign))
    assert cost({k: plan.weight_bits.get(k, 8) for k in shapes}) <= min(fits) + 0.02


def test_budget_below_the_lowest_bits_is_refused(tmp_path):
    from murso_edge.mixed.select import minimum_bytes

    shapes = {"a": (10000, 10), "b": (40000, 10)}
    assert minimum_bytes(shapes, [8, 4, 3, 2], ["b"]) == layer_bytes(10000, 10, 2) + layer_bytes(40000, 10, 8)


def test_block_cached_sensitivity_equals_full_forwards():
    from murso_edge.metrics.esa import esa_score
    from murso_edge.qat.prepare import deployable_float
    from murso_edge.sensitivity import Images, SensitivitySettings, measure, paired, quantize_weight

    torch.manual_seed(0)
    model = _tiny_model()
    rng = np.random.default_rng(0)
    q = rng.standard_normal((16, 4))
    images = Images(rng.standard_normal((16, 3, H, W)).astype(np.float32), q / np.linalg.norm(q, axis=1, keepdims=True),
                    np.tile([0.0, 0.0, 8.0], (16, 1)) + rng.normal(0, 0.3, (16, 3)))  # fmt: skip
    cfg = SensitivitySettings(n=16, batch_size=8, weight_bits=[2], input_bits=[])
    layers = ["features.3.conv.1.0", "ori.1"]
    res = measure(model, images, cfg, layers, progress=False)
    ref = deployable_float(model)
    with torch.no_grad():
        q0, t0 = ref.predict(torch.from_numpy(images.x))
    base = esa_score(images.q, images.t, q0.numpy(), t0.numpy())["per_image"]["score"]
    for row, layer in zip(res["rows"], layers, strict=True):
        m = deployable_float(model)
        mod = dict(m.named_modules())[layer]
        with torch.no_grad():
            mod.weight.copy_(quantize_weight(mod.weight, 2))
            qq, tt = m.predict(torch.from_numpy(images.x))
        s = esa_score(images.q, images.t, qq.numpy(), tt.numpy())["per_image"]["score"]
        assert row["all"]["esa_rel"] == pytest.approx(paired(base, s)["esa_rel"], rel=1e-6, abs=1e-9)
        assert row["all"]["esa_rel"] != 0.0


def test_validation_verdict_says_when_the_images_cannot_carry_it():
    """A 3 % limit checked on 64 images (SE ~2.5 %, the mixed-esa3 run) is no verdict; on 2000 it is."""
    from murso_edge.mixed.stage import verdict

    assert verdict({"esa_rel": 0.0086, "esa_rel_se": 0.0252}, 0.03) == (True, False)
    assert verdict({"esa_rel": 0.0086, "esa_rel_se": 0.005}, 0.03) == (True, True)
    assert verdict({"esa_rel": 0.05, "esa_rel_se": 0.005}, 0.03) == (False, True)
    assert verdict({"esa_rel": 0.04, "esa_rel_se": 0.01}, 0.03) == (False, False)
    assert verdict(None, 0.03) == (True, True)


def test_weight_fake_quant_grid():
    from murso_edge.sensitivity import quantize_weight

    w = torch.tensor([[0.3, -0.9, 0.1], [2.0, 1.0, -0.4]])
    got = quantize_weight(w, 3)  # 7 levels: scale max|w| / 3 per row
    s = torch.tensor([0.3, 2.0 / 3])
    assert torch.allclose(got, torch.round(w / s[:, None]).clamp(-3, 3) * s[:, None])
    assert len(torch.unique(quantize_weight(torch.randn(1, 1000), 2))) == 3


def _mixed_recipe(d: Path, model: Path, stage: dict) -> Path:
    import yaml

    cal = d / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    rec = {"format_version": 2, "model": {"path": str(model)}, "eval": {"n": 8, "batch_size": 8},
           "calibration": str(cal), "stages": [{"kind": "mixed_precision", **stage}],
           "latency": {"runs": 30, "warmup": 0}, "output": str(d / "out")}  # fmt: skip
    p = d / "rec.yaml"
    p.write_text(yaml.safe_dump(rec))
    return p


@pytest.mark.parametrize(
    ("stage", "field"),
    [
        ({"param_bytes": 100000, "weight_choices": [8, 5, 2]}, "stages.0.mixed_precision.weight_choices"),
        ({"param_bytes": 100000, "keep_8bit": ["head.*"]}, "stages.0.mixed_precision.keep_8bit"),
        ({"param_bytes": "zu3eg.sram"}, "stages.0.mixed_precision.param_bytes"),
        ({"param_bytes": 0}, "stages.0.mixed_precision.param_bytes"),
        ({"max_esa_rel": 0.03, "validation": {"n": 4}}, "stages.0.mixed_precision.validation.n"),
    ],
)
def test_bad_mixed_settings_are_one_line_exit_2(tmp_path, tiny_checkpoint, stage, field):
    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    rec = _mixed_recipe(tmp_path, tiny_checkpoint, stage)
    r = CliRunner().invoke(app, ["quantize", "--recipe", str(rec)])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and f"field '{field}'" in lines[0], r.output
    assert not (tmp_path / "out").exists()


def test_budget_below_the_model_at_two_bits_is_exit_2(tmp_path, tiny_checkpoint):
    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    rec = _mixed_recipe(tmp_path, tiny_checkpoint, {"param_bytes": 1000, "images": 32})
    r = CliRunner().invoke(app, ["quantize", "--recipe", str(rec)])
    lines = [ln for ln in r.output.splitlines() if ln.strip() and "field" in ln]
    assert r.exit_code == 2 and len(lines) == 1 and "field 'param_bytes': 1,000 B is below" in lines[0], r.output
    assert not (tmp_path / "out" / "report.json").exists()


@pytest.mark.slow
def test_mixed_precision_stage_end_to_end(tmp_path, tiny_checkpoint):
    """quantize with a mixed_precision stage: the report's candidate declares its per-layer bits, its packed bytes
    are the gate's count of the artifact and fit the budget; the accuracy control's verdict is recorded."""
    import json

    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    stage = {"param_bytes": 1_500_000, "max_esa_rel": 0.5, "images": 32, "batch_size": 16,
             "scheme": {"weights": "per_channel", "activations": "int8"}, "calibration_images": 8,
             "sensitivity": {"n": 8, "batch_size": 8}, "validation": {"n": 12}}  # fmt: skip
    rec = _mixed_recipe(tmp_path, tiny_checkpoint, stage)
    r = CliRunner().invoke(app, ["quantize", "--recipe", str(rec)])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    cand = rep["candidates"]["mixed"]
    assert cand["precision"] == "mixed" and cand["numerics"]["layers"]
    assert all(b in (2, 3, 4) for b in cand["numerics"]["layers"].values())
    art = tmp_path / "out" / cand["file"]
    assert cand["param_bytes_packed"] == analyse(art).param_bytes_packed <= 1_500_000 < cand["param_bytes"]
    ctl = rep["stages"][0]["details"]["mixed"]["accuracy_control"]
    # the limit is checked on its own validation images (12), not on the 8 the sensitivity scored: images 8..19
    assert isinstance(ctl["met"], bool) and ctl["rounds"][0]["val"]["n"] == 12 and ctl["validation"]["n"] == 12
    assert ctl["validation"]["first_image"] == 8
    assert isinstance(ctl["conclusive"], bool)
    # measured against the stage's input (the default reference) and the recipe's float model, both recorded
    assert set(ctl["rounds"][0]["val_vs"]) == {"input", "float"}
    assert ctl["rounds"][0]["val"] == ctl["rounds"][0]["val_vs"]["input"]
    r = CliRunner().invoke(
        app,
        [
            "gate",
            "--report",
            str(tmp_path / "out" / "report.json"),
            "--target",
            "zu3eg",
            "--budget",
            str(Path(__file__).parents[1] / "recipes/budgets/fpga-bram.yaml"),
        ],
    )
    gate_json = tmp_path / "out" / "gate-zu3eg" / "gate.json"
    gate = [c for c in json.loads(gate_json.read_text())["checks"] if c["id"] == "param_bytes"]
    assert gate[0]["value"] == cand["param_bytes_packed"] and gate[0]["limit"] == 950000, r.output
    pl = [c for c in json.loads(gate_json.read_text())["checks"] if c["id"] == "pl_memory_bytes"]
    lb = analyse(art).line_buffer_bits  # fpga-bram.yaml: packed parameters + FINN line buffers against the BRAM
    assert lb > 0 and pl[0]["value"] == cand["param_bytes_packed"] + -(-lb // 8) and pl[0]["limit"] == 950000


def test_sensitivity_command_writes_table_json_and_plot(tmp_path, tiny_checkpoint):
    import json

    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    stage = {"param_bytes": 1_000_000, "sensitivity": {"n": 8, "batch_size": 8, "weight_bits": [2], "input_bits": [4]}}
    rec = _mixed_recipe(tmp_path, tiny_checkpoint, stage)
    out, png = tmp_path / "sens", tmp_path / "s.png"
    r = CliRunner().invoke(app, ["sensitivity", "--recipe", str(rec), "--out", str(out), "--plot", str(png)])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "sensitivity.json").read_text())
    assert res["n_images"] == 8 and len(res["rows"]) == 2 * 54  # every Conv/Linear, W2 and A4
    assert {row["what"] for row in res["rows"]} == {"weights", "input"}
    table = (out / "sensitivity.md").read_text()
    assert table.count("\n") == 2 + 54 and "| features.0.0 |" in table
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_qat_stage_with_narrow_bits_writes_qcdq(tmp_path, tiny_checkpoint):
    """A plain ``qat`` stage given ``scheme.weight_bits`` / ``input_bits`` (the bits fixed by hand rather than
    searched) must write the QCDQ form too: without the Clips, onnxruntime would run its 4-bit inputs at 8 bits and
    the packed bytes would count 8-bit weights. Checked against the artifact itself and the torch fake-quant ESA."""
    import json

    import yaml
    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    rec = _mixed_recipe(tmp_path, tiny_checkpoint, {})
    recipe = yaml.safe_load(rec.read_text())
    recipe["stages"] = [{"kind": "qat", "name": "w-fixed", "images": 16, "batch_size": 8, "calibration_images": 8,
                         "scheme": {"weights": "per_channel", "activations": "int8", "weight_bits": WEIGHT_BITS,
                                    "input_bits": INPUT_BITS}}]  # fmt: skip
    rec.write_text(yaml.safe_dump(recipe))
    r = CliRunner().invoke(app, ["quantize", "--recipe", str(rec)])
    assert r.exit_code == 0, r.output
    cand = json.loads((tmp_path / "out" / "report.json").read_text())["candidates"]["w-fixed"]
    assert cand["precision"] == "mixed"
    art = tmp_path / "out" / cand["file"]
    ranges = _clip_ranges(onnx.load(str(art)))
    assert ranges["/features/features.5/conv/conv.2/Conv:w"] == (-3, 3)
    assert ranges["/pos/pos.0/Gemm:x"] == (-8, 7)
    assert cand["param_bytes_packed"] == analyse(art).param_bytes_packed < cand["param_bytes"]
    # the artifact computes what the fake-quantized torch graph computed: the same ESA on the same images
    assert cand["metrics"]["esa"] == pytest.approx(cand["torch_metrics"]["esa"], rel=1e-5)


def test_validation_check_measures_against_the_input_and_the_float_model(stage_context):
    """The max_esa_rel check scores the candidate against both references: a candidate that *is* the recipe's
    float model changes by exactly 0 against ``float`` and by the input model's own difference against ``input``
    (computed here from the two models' per-image scores); ``reference`` picks which one the verdict reads."""
    import copy

    from murso_edge.mixed.stage import MixedPrecisionSettings, _ValidationCheck, per_image_scores
    from murso_edge.model import MobileURSONet
    from murso_edge.qat.prepare import deployable_float

    torch.manual_seed(0)
    float_model = MobileURSONet(bins=4, position_encoding="uv_logz").eval()
    received = copy.deepcopy(float_model)
    with torch.no_grad():
        received.pos[0].bias.add_(torch.tensor([0.05, -0.05, 0.1]))
    ctx = stage_context(float_model)
    for reference in ("input", "float"):
        cfg = MixedPrecisionSettings.model_validate(
            {"param_bytes": 10**6, "images": 8, "batch_size": 4, "validation": {"n": 8, "reference": reference}}
        )
        check = _ValidationCheck(cfg, received, ctx)
        chosen, every = check.changes(deployable_float(float_model))
        assert every["float"]["esa_rel"] == 0.0 and every["float"]["n"] == 8
        s_float = per_image_scores(deployable_float(float_model), check.images, 8)
        s_input = per_image_scores(deployable_float(received), check.images, 8)
        assert every["input"]["esa_rel"] == pytest.approx((s_float - s_input).mean() / s_input.mean())
        assert abs(every["input"]["esa_rel"]) > 1e-4
        assert chosen == every[reference]


def test_validation_images_follow_the_images_the_plan_was_chosen_on(stage_context):
    """The max_esa_rel check scores images the sensitivity did not (the plan was chosen on those): with both on
    images of the same seed (a synthetic split's images depend on its seed alone), it starts where the
    sensitivity's images end; on another seed at 0, and where ``first_image`` says when it is set. Compared with
    labels rendered directly by index."""
    from murso_edge.data.geometry import Camera
    from murso_edge.data.sources import scene_of
    from murso_edge.data.synthetic import render_sample
    from murso_edge.mixed.stage import MixedPrecisionSettings, ValidationCheck, _ValidationCheck, validation_offset
    from murso_edge.model import MobileURSONet

    sens = {"n_images": 8, "settings": {"split": "val", "seed": 1, "n": 8}}
    assert validation_offset(ValidationCheck(), sens) == 8
    assert validation_offset(ValidationCheck(seed=5), sens) == 0
    assert validation_offset(ValidationCheck(), {**sens, "settings": {"split": "train", "seed": 2}}) == 0
    # the images depend on the seed alone: "train" rendered from seed 1 *is* the check's images; seed None: the split's
    assert validation_offset(ValidationCheck(), {**sens, "settings": {"split": "train", "seed": 1}}) == 8
    assert validation_offset(ValidationCheck(), {**sens, "settings": {"split": "val", "seed": None}}) == 8
    assert validation_offset(ValidationCheck(seed=None), {**sens, "settings": {"split": "test", "seed": None}}) == 0
    assert validation_offset(ValidationCheck(first_image=3), sens) == 3

    torch.manual_seed(0)
    model = MobileURSONet(bins=4, position_encoding="uv_logz").eval()
    ctx = stage_context(model)
    cfg = MixedPrecisionSettings.model_validate(
        {"param_bytes": 10**6, "images": 8, "batch_size": 4, "validation": {"n": 8}}
    )
    check = _ValidationCheck(cfg, model, ctx, validation_offset(cfg.validation, sens))
    pre = ctx.pre
    cam = Camera.speed().resized(pre.input_width, pre.input_height)
    for k in range(8):
        _, q, t = render_sample(1, 8 + k, cam, scene_of(ctx.meta))
        np.testing.assert_array_equal(check.images.q[k], q)
        np.testing.assert_array_equal(check.images.t[k], t)
    with pytest.raises(pydantic.ValidationError, match="first_image"):
        MixedPrecisionSettings.model_validate({"param_bytes": 10**6, "validation": {"first_image": -1}})
