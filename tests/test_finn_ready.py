"""Issue 26, the FPGA engineer's view of ``export --backend qonnx``: the FINN-ready rewrite and the line buffers.

References are independent of the code under test: qonnx's own executor (and its ``quant`` function) before and
after each rewrite, onnxruntime on the QCDQ artifact, and line-buffer sizes computed by hand from FINN's
sliding-window depth formula (docstrings).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from murso_edge.budget.line_buffers import bram18, line_buffer, window_depth

pytest.importorskip("qonnx", reason="the qonnx package is not installed (pip install 'murso-edge[fpga]')")

sys.path.insert(0, str(Path(__file__).parent))


def test_line_buffer_of_a_3x3_conv_by_hand():
    """A 3x3 conv, stride 1, padding 1, on an input of C = 8 channels, H = 16 rows, W = 10 columns at 4 bits.
    FINN pads first (FMPadding), so the window generator sees W = 10 + 2 = 12 columns. Its buffer (RTL SWG,
    default style, SIMD = 1): ((K - 1) * W + (K - 1) + 1) * C = (2 * 12 + 2 + 1) * 8 = 216 words of 4 bits =
    864 bits; one RAMB18 (216 deep x 4 wide fits any aspect ratio, e.g. 36x512).
    Stride 2: + max(0, (s_w - 1) - K * K) * C = 0 and + max(0, (s_h - 1) * W - K * K) * C = (12 - 9) * 8 = 24
    -> 240 words, 960 bits. Unpadded (W = 10): (2 * 10 + 3) * 8 = 184 words, 736 bits. A depthwise 3x3 buffers
    the same (the formula has no group). A pointwise stride-1 unpadded conv has no window generator."""
    lb = line_buffer("c", [3, 3], [1, 1], [1, 1, 1, 1], (8, 16, 10), 4)
    assert (lb.padded_width, lb.depth, lb.line_buffer_bits, lb.bram18) == (12, 216, 864, 1)
    lb2 = line_buffer("c", [3, 3], [2, 2], [1, 1, 1, 1], (8, 16, 10), 4)
    assert (lb2.depth, lb2.line_buffer_bits) == (240, 960)
    assert line_buffer("c", [3, 3], [1, 1], [0, 0, 0, 0], (8, 16, 10), 4).line_buffer_bits == 736
    assert line_buffer("c", [1, 1], [1, 1], [0, 0, 0, 0], (8, 16, 10), 4) is None
    assert line_buffer("c", [1, 1], [2, 2], [0, 0, 0, 0], (8, 16, 10), 4) is not None  # strided pointwise: a window


def test_line_buffer_block_rams_by_hand():
    """3x3, stride 1, pad 1 on 32 channels x 192 columns at 8 bits: W = 194, (2 * 194 + 3) * 32 = 12,512 words
    of 8 bits = 100,096 bits. RAMB18 shapes: 1x16384 -> 8 * 1 = 8 blocks, 2x8192 -> 4 * 2 = 8, 4x4096 -> 2 * 4 = 8,
    9x2048 -> 1 * ceil(12512 / 2048) = 7, 18x1024 -> 13, 36x512 -> 25: 7 RAMB18."""
    assert window_depth((3, 3), (1, 1), 194, 32) == 12512
    lb = line_buffer("c", [3, 3], [1, 1], [1, 1, 1, 1], (32, 120, 192), 8)
    assert (lb.line_buffer_bits, lb.bram18) == (100096, 7)
    assert bram18(12512, 8) == 7


def test_finn_own_swg_estimate_by_hand():
    """FINN's RTL sliding-window estimate (``bram_estimation``): the RAMB18 width from the depth (<= 512: 36, <= 1024:
    18, <= 2048: 9, <= 4096: 4, <= 8192: 2, else 1), 16384-deep columns, the remainder at its own width.
    18,240 words x 7 bits (a 960-channel depthwise 3x3 on 6 + 2 columns: (2 * 8 + 3) * 960): one full column of
    7 one-bit blocks + the 1,856-deep rest at 9 bits wide (1 block) = 8; one shape for all (ours): 9x2048 ->
    ceil(18240 / 2048) = 9. 12,512 x 8 (> 8192: 1 bit wide): 8 blocks (ours 7). 216 x 4: 1 (both)."""
    from murso_edge.budget.line_buffers import bram18_finn_swg

    lb = line_buffer("dw", [3, 3], [1, 1], [1, 1, 1, 1], (960, 4, 6), 7)
    assert (lb.depth, lb.bram18_finn, lb.bram18) == (18240, 8, 9)
    assert bram18_finn_swg(12512, 8) == 8 and bram18_finn_swg(216, 4) == 1


def _quant_model(hi: float, scale: float, bits: int):
    """x -> Clip(0, hi) -> Quant(scale, signed, ``bits``) -> y, as qonnx's QCDQToQuant writes a ReLU6 input."""
    from qonnx.core.modelwrapper import ModelWrapper

    inits = [numpy_helper.from_array(np.array(v, np.float32), n)
             for n, v in (("lo", 0.0), ("hi", hi), ("s", scale), ("z", 0.0), ("b", float(bits)))]  # fmt: skip
    nodes = [
        helper.make_node("Clip", ["x", "lo", "hi"], ["c"], name="relu6"),
        helper.make_node("Quant", ["c", "s", "z", "b"], ["y"], name="q", domain="qonnx.custom_op.general",
                         signed=1, narrow=0, rounding_mode="ROUND"),
    ]  # fmt: skip
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4001])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4001])], inits)  # fmt: skip
    from qonnx.transformation.infer_shapes import InferShapes

    return ModelWrapper(helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])).transform(InferShapes())


@pytest.mark.parametrize(("scale", "bits", "folds"), [(6 / 127.5, 8, 7), (0.04, 8, 7), (6 / 7.5, 4, 3), (0.1, 8, None)])
def test_relu6_clip_folds_only_where_exact(scale, bits, folds):
    """On a dense grid of inputs (-10 .. 30, step 0.01, every rounding boundary of these scales crossed) qonnx's
    executor gives the same output before and after the fold; the 0.1 scale (127 * 0.1 = 12.7 > 6) is kept with
    its reason (a Relu would pass codes above 6)."""
    from qonnx.core.onnx_exec import execute_onnx

    from murso_edge.export.backends.finn_ready import fold_relu6_clips, quant_params

    x = {"x": np.linspace(-10, 30, 4001, dtype=np.float32)[None]}
    model = _quant_model(6.0, scale, bits)
    before = execute_onnx(model, x)["y"]
    folded, kept = fold_relu6_clips(model)
    if folds is None:
        assert not folded and "upper bound 6 lies inside" in kept[0] and model.graph.node[0].op_type == "Clip"
        return
    assert not kept and [n.op_type for n in model.graph.node] == ["Relu", "Quant"]
    p = quant_params(model, model.graph.node[1])
    assert (p["bits"], p["signed"], p["narrow"]) == (folds, 0, 0)
    np.testing.assert_array_equal(execute_onnx(model, x)["y"], before)


@pytest.mark.parametrize("keepdims", [1, 0])
def test_reduce_mean_becomes_global_average_pool(keepdims):
    from qonnx.core.modelwrapper import ModelWrapper
    from qonnx.core.onnx_exec import execute_onnx
    from qonnx.transformation.infer_shapes import InferShapes

    from murso_edge.export.backends.finn_ready import reduce_mean_to_gap

    out_shape = [1, 5, 1, 1] if keepdims else [1, 5]
    g = helper.make_graph(
        [helper.make_node("ReduceMean", ["x", "axes"], ["y"], name="pool", keepdims=keepdims)], "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 5, 6, 7])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)],
        [numpy_helper.from_array(np.array([-2, -1], np.int64), "axes")],
    )  # fmt: skip
    model = ModelWrapper(helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])).transform(InferShapes())
    x = {"x": np.random.default_rng(0).standard_normal((1, 5, 6, 7)).astype(np.float32)}
    before = execute_onnx(model, x)["y"]
    assert reduce_mean_to_gap(model) == ["pool"]
    assert [n.op_type for n in model.graph.node] == ["GlobalAveragePool"] + ([] if keepdims else ["Flatten"])
    after = execute_onnx(model, x)["y"]
    assert after.shape == before.shape
    np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-7)


@pytest.fixture(scope="module")
def int8_mixed(tmp_path_factory):
    """test_mixed's tiny model (2/3/4-bit weights, two 4-bit inputs, int8 symmetric activations) as QCDQ, and its
    FINN-ready QONNX export."""
    import torch
    from test_mixed import H, W, _batches, _meta, _scheme, _tiny_model

    from murso_edge.export.backends.qonnx import write_qonnx
    from murso_edge.qat.prepare import calibrate, freeze_observers, prepare_qat_model
    from murso_edge.qat.qcdq import export_qcdq

    torch.manual_seed(0)
    scheme = _scheme("int8")
    prepared, quantizer = prepare_qat_model(_tiny_model(), scheme, (H, W))
    calibrate(prepared, _batches(2))
    freeze_observers(prepared)
    d = tmp_path_factory.mktemp("finn")
    path = d / "model_mixed.onnx"
    export_qcdq(prepared, scheme, quantizer.quantized, _meta(), path)
    files = write_qonnx(path, d / "qonnx")
    return {"qcdq": path, "dir": d / "qonnx", "files": files, "batches": _batches}


@pytest.mark.slow  # QAT prepare + export + qonnx's Python executor: ~45 s on 2 shared cores
def test_finn_ready_export_has_no_violation_and_the_same_poses(int8_mixed):
    """The rewritten graph: no Clip, no ReduceMean, every Quant after a Relu unsigned and not narrow (one bit fewer
    than the signed container), finn_check lists 0 violations; qonnx's executor on it equals onnxruntime on the
    QCDQ artifact (measured 0.0 on two images; tolerance 1e-5 as test_mixed's qonnx parity), and bit for bit
    onnxruntime without graph optimizations (its QDQ -> QLinear fusion is the only thing that may differ: measured
    3e-3 / 5e-2 on a real-size 8-bin graph, docs/mixed-precision.md)."""
    from qonnx.core.modelwrapper import ModelWrapper

    from murso_edge.export.backends.finn_ready import quant_params
    from murso_edge.export.backends.qonnx import CHECK_FILE, QONNX_FILE, execute_qonnx

    check = json.loads((int8_mixed["dir"] / CHECK_FILE).read_text())
    assert check["format_version"] == 2 and check["violations"] == [], check["violations"]
    model = ModelWrapper(str(int8_mixed["dir"] / QONNX_FILE))
    ops = [n.op_type for n in model.graph.node]
    assert "Clip" not in ops and "ReduceMean" not in ops and ops.count("GlobalAveragePool") == 1
    relus = [n for n in model.graph.node if n.op_type == "Relu"]
    assert len(relus) == 35 == len(check["rewrites"]["relu6_clip_to_relu_unsigned_quant"])  # 17 blocks x 2 + the last
    for r in relus:
        (q,) = model.find_consumers(r.output[0])
        p = quant_params(model, q)
        assert q.op_type == "Quant" and p["signed"] == 0 and p["narrow"] == 0 and p["bits"] == 7
    assert all(f["unsigned_bits"] == f["bits"] - 1 for f in check["rewrites"]["relu6_clip_to_relu_unsigned_quant"])
    x = int8_mixed["batches"](1, seed=7, bs=2)[0]
    got = execute_qonnx(int8_mixed["dir"] / QONNX_FILE, x)
    want = ort.InferenceSession(str(int8_mixed["qcdq"]), providers=["CPUExecutionProvider"]).run(
        ["pos", "ori"], {"image": x}
    )
    np.testing.assert_allclose(got["pos"], want[0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["ori"], want[1], rtol=0, atol=1e-5)
    # bit for bit against onnxruntime without its graph optimizations (no QLinear fusion: the same float ops)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    plain = ort.InferenceSession(str(int8_mixed["qcdq"]), so, providers=["CPUExecutionProvider"])
    plain_pos, plain_ori = plain.run(["pos", "ori"], {"image": x})
    np.testing.assert_array_equal(got["pos"], plain_pos)
    np.testing.assert_array_equal(got["ori"], plain_ori)


@pytest.mark.slow
def test_line_buffers_in_the_check_and_the_gate_agree(int8_mixed, tmp_path):
    """finn_check's line buffers (read on the QONNX graph) equal budget.graph's (read on the QCDQ artifact, for the
    gate); the stem by hand: 3x3, stride 2, pad 1 on 3 x 40 x 64 at 8 bits (the image Quant): W = 66,
    ((2 * 66) + 3) * 3 = 405 words + (s_h - 1) * W - 9 = 57 pixels * 3 = 171 of stride pre-load = 576 words,
    4,608 bits. A depthwise 3x3 after a ReLU6 reads 7-bit unsigned codes."""
    from murso_edge.budget.gate import Limits, _pl_memory_check
    from murso_edge.budget.graph import analyse
    from murso_edge.budget.targets import load_target
    from murso_edge.export.backends.qonnx import CHECK_FILE

    check = json.loads((int8_mixed["dir"] / CHECK_FILE).read_text())
    rep = analyse(int8_mixed["qcdq"])
    assert {x.name: x.line_buffer_bits for x in rep.layers if x.line_buffer_bits} == {
        x["node"]: x["line_buffer_bits"] for x in check["line_buffers"]
    }
    stem = check["line_buffers"][0]
    assert stem["node"].endswith("features.0.0/Conv") and (stem["depth"], stem["line_buffer_bits"]) == (576, 4608)
    dw = next(x for x in check["line_buffers"] if "features.1/conv/conv.0" in x["node"])
    assert dw["bits"] == 7 and dw["in_shape"][0] == 32
    assert check["line_buffer_bits_total"] == rep.line_buffer_bits > 0
    lb_blocks = sum(x["bram18"] for x in check["line_buffers"])
    assert check["bram18_total_with_line_buffers"] == check["bram18_total"] + lb_blocks
    row = _pl_memory_check(rep, Limits(pl_memory_bytes_max="bram"), load_target("zu3eg"))[0]
    assert row["value"] == rep.param_bytes_packed + -(-rep.line_buffer_bits // 8) and row["limit"] == 950000
    assert _pl_memory_check(rep, Limits(), load_target("zu3eg")) == []
    # the export seam's manifest carries the same figures as its one-look summary
    from types import SimpleNamespace

    from murso_edge.export.backends.qonnx import build

    finn = build(SimpleNamespace(artifact=int8_mixed["qcdq"]), tmp_path).manifest["finn"]
    assert finn == {"violations": 0, "bram18_weights": check["bram18_total"], "line_buffer_bits": rep.line_buffer_bits,
                    "bram18_line_buffers": lb_blocks, "bram18_total": check["bram18_total"] + lb_blocks}  # fmt: skip


def test_rewrite_kept_clip_is_named_in_the_check():
    """A ReLU6 whose Quant reaches above 6 keeps its Clip, and finn_check names it with the reason."""
    from murso_edge.export.backends.finn_ready import finn_ready
    from murso_edge.export.backends.qonnx import finn_check

    model, record = finn_ready(_quant_model(6.0, 0.1, 8))
    check = finn_check(model, record)
    assert any("relu6: Clip(0, 6) kept" in v for v in check["violations"])
    assert any(v.startswith("op Clip (1x") for v in check["violations"])
