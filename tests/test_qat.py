"""QAT (torchao PT2E): fake quantization where the deployed QDQ graph quantizes, an ONNX artifact that onnxruntime
runs exactly as the converted torch model computes, and schemes that are what they claim (per-tensor weights,
power-of-two scales, no float Conv/Gemm)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torchao.quantization.pt2e.quantizer import DerivedQuantizationSpec, SharedQuantizationSpec
from torchao.quantization.pt2e.quantizer.quantizer import Q_ANNOTATION_KEY

from murso_edge.compress.pow2 import best_offset, offset_errors, pow2_array, round_qdq_scales_pow2
from murso_edge.errors import UserError
from murso_edge.model import MobileURSONet
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing
from murso_edge.model.ursonet import decode_orientation, decode_position
from murso_edge.qat.check import describe_proto, describe_qdq, is_pow2
from murso_edge.qat.export import export_qdq, scoped_name
from murso_edge.qat.observers import ActivationObserver, WeightObserver, end_calibration, pow2_scale
from murso_edge.qat.prepare import calibrate, convert, deployable_float, prepare_qat_model
from murso_edge.qat.quantizer import MursoQuantizer, module_path
from murso_edge.qat.scheme import QatScheme

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
H, W = 40, 64
aten = torch.ops.aten
STEM = "/features/features.0/features.0.0/Conv"
N_CONV, N_LINEAR, N_ADD = 52, 2, 10  # MobileNet-v2 features (torchvision layout) + the two heads


def _tiny_model() -> MobileURSONet:
    torch.manual_seed(0)
    return MobileURSONet(bins=4, position_encoding="uv_logz").eval()


def _meta() -> CheckpointMeta:
    return CheckpointMeta(
        model=_tiny_model().config,
        preprocessing=Preprocessing(input_width=W, input_height=H),
        training={"recipe": {"data": {"scene": {"distance_max": 20.0}}}},
    )


def _batches(n: int, seed: int = 0, bs: int = 4):
    rng = np.random.default_rng(seed)
    return [rng.standard_normal((bs, 3, H, W)).astype(np.float32) for _ in range(n)]


def _annotated_graph(scheme: QatScheme):
    gm = torch.export.export(deployable_float(_tiny_model()), (torch.zeros(2, 3, H, W),)).module()
    q = MursoQuantizer(scheme)
    q.annotate(gm)
    q.validate(gm)
    return gm, q


def _ann(node):
    return node.meta.get(Q_ANNOTATION_KEY)


def test_quantizer_annotates_conv_relu6_add_pool_and_heads_as_deployed():
    gm, q = _annotated_graph(QatScheme(weights="per_tensor"))
    nodes = [n for n in gm.graph.nodes if n.op == "call_function"]
    convs = [n for n in nodes if n.target == aten.conv2d.default]
    linears = [n for n in nodes if n.target == aten.linear.default]
    assert (len(convs), len(linears), len(q.quantized)) == (N_CONV, N_LINEAR, N_CONV + N_LINEAR)
    for conv in [*convs, *linears]:
        ann = _ann(conv)
        x, w, b = conv.args[:3]
        assert set(ann.input_qspec_map) == {x, w, b}, conv.name  # activation, weight and (int32) bias
        w_spec = ann.input_qspec_map[w]
        assert w_spec.dtype == torch.int8 and w_spec.qscheme == torch.per_tensor_symmetric
        bias = ann.input_qspec_map[b]
        assert isinstance(bias, DerivedQuantizationSpec) and bias.dtype == torch.int32
        assert bias.derived_from == [(x, conv), (w, conv)]
    relu6 = [n for n in nodes if n.target in (aten.hardtanh.default, aten.hardtanh_.default)]
    assert len(relu6) == 35 and all(tuple(n.args[1:3]) == (0.0, 6.0) for n in relu6)
    for act in relu6:
        conv = act.args[0]
        # one quantization point after the fused Conv+ReLU6, none between them
        assert _ann(conv).output_qspec is None and _ann(act).output_qspec is not None
    projections = [c for c in convs if not any(u in relu6 for u in c.users)]
    assert len(projections) == N_CONV - 35 and all(_ann(c).output_qspec is not None for c in projections)
    adds = [n for n in nodes if n.target == aten.add.Tensor]
    assert len(adds) == N_ADD
    assert all(_ann(a).output_qspec is not None and len(_ann(a).input_qspec_map) == 2 for a in adds)
    (pool,) = [n for n in nodes if n.target == aten.adaptive_avg_pool2d.default]
    (flat,) = [n for n in nodes if n.target == aten.flatten.using_ints]
    assert _ann(pool).output_qspec is not None
    assert isinstance(_ann(flat).output_qspec, SharedQuantizationSpec)
    assert all(_ann(n).output_qspec is None for n in linears)  # float head outputs, as the PTQ artifact
    assert not any(n.target == aten.dropout.default for n in nodes)


def test_quantizer_keep_float_and_per_channel_weights():
    gm, q = _annotated_graph(QatScheme(weights="per_channel", keep_float=["features.0.0"]))
    stem = next(n for n in gm.graph.nodes if n.op == "call_function" and n.target == aten.conv2d.default)
    assert module_path(stem) == "features.0.0" and _ann(stem) is None
    assert q.float_layers == ["features.0.0"] and len(q.quantized) == N_CONV + N_LINEAR - 1
    second = [n for n in gm.graph.nodes if n.op == "call_function" and n.target == aten.conv2d.default][1]
    spec = _ann(second).input_qspec_map[second.args[1]]
    assert spec.qscheme == torch.per_channel_symmetric and spec.ch_axis == 0
    with pytest.raises(UserError, match="matches no Conv/Linear"):  # a user's pattern: one line, not a traceback
        _annotated_graph(QatScheme(keep_float=["features.99.*"]))


def test_scheme_rejects_pow2_per_channel():
    with pytest.raises(ValueError, match="per_tensor"):
        QatScheme(weights="per_channel", pow2=True)


def test_pow2_rounding_of_scales():
    # 0.3 lies between 2^-2 and 2^-1, log2 0.3 = -1.74: up -> 0.5, nearest -> 0.25; an exact 2^k stays itself
    s = np.array([0.3, 0.25, 2.0**-20 * 1.0000001], np.float32)
    assert pow2_array(s).tolist() == [0.5, 0.25, 2.0**-19] and pow2_array(s).dtype == np.float32
    assert pow2_array(s, "nearest").tolist() == [0.25, 0.25, 2.0**-20]
    # the observers' tensor rounding is the same function (QAT and its PTQ twin round alike)
    assert pow2_scale(torch.from_numpy(s)).tolist() == [0.5, 0.25, 2.0**-19]
    assert is_pow2(np.array([0.5, 2.0**-12, 8.0])) and not is_pow2(np.array([0.5, 0.3])) and not is_pow2(np.array([]))


def test_activation_observer_calibrates_minmax_then_follows_moving_average():
    obs = ActivationObserver(quant_min=0, quant_max=255, dtype=torch.uint8, averaging_constant=0.5)
    obs(torch.tensor([0.0, 1.0]))
    obs(torch.tensor([-2.0, 0.5]))
    obs(torch.tensor([0.0, 0.25]))
    assert (obs.min_val.item(), obs.max_val.item()) == (-2.0, 1.0)  # union of the calibration batches
    end_calibration(obs)
    obs(torch.tensor([0.0, 3.0]))
    assert (obs.min_val.item(), obs.max_val.item()) == (-1.0, 2.0)  # halfway to the new batch's range
    obs.pow2 = True
    s, z = obs.calculate_qparams()
    assert is_pow2(s.numpy()) and s.item() >= 3.0 / 255  # rounded up: the range [-1, 2] still fits
    assert int(z) == round(1.0 / s.item())


def _outlier_data() -> np.ndarray:
    """A million small values and one outlier: rounding *up* keeps the outlier and wastes resolution on the rest,
    rounding to the nearest power in log2 is also too coarse; the best power of two clips the outlier."""
    rng = np.random.default_rng(0)
    return np.concatenate([rng.normal(0.0, 0.05, 1_000_000), [5.0]]).astype(np.float32)


def _brute_force_pow2(x: np.ndarray, lo: int = -127, hi: int = 127) -> float:
    """The 2^k (any k from 2^-16 to 2^2) with the smallest squared int8 quantization error, by exhaustive search."""
    x = x.astype(np.float64)
    errs = {k: np.square(np.clip(np.round(x / 2.0**k), lo, hi) * 2.0**k - x).sum() for k in range(-16, 3)}
    return 2.0 ** min(errs, key=errs.get)


def test_pow2_mse_rule_picks_the_power_of_two_with_least_error():
    x = _outlier_data()
    best = _brute_force_pow2(x)
    up, nearest = float(pow2_array(5.0 / 127)), float(pow2_array(5.0 / 127, "nearest"))
    assert best not in (up, nearest) and (up, nearest) == (2.0**-4, 2.0**-5)  # the case the rule exists for
    # weights: the observer measures the error on the weights themselves
    w_obs = WeightObserver(quant_min=-127, quant_max=127, dtype=torch.int8, qscheme=torch.per_tensor_symmetric,
                           pow2=True, pow2_rounding="mse")  # fmt: skip
    w_obs(torch.from_numpy(x))
    assert w_obs.calculate_qparams()[0].item() == best
    # activations: a min/max pass, then the error pass over the same calibration batches
    a_obs = ActivationObserver(quant_min=-127, quant_max=127, dtype=torch.int8, qscheme=torch.per_tensor_symmetric,
                               pow2=True, pow2_rounding="mse")  # fmt: skip
    chunks = np.array_split(x, 4)
    for c in chunks:
        a_obs(torch.from_numpy(c))
    assert a_obs.calculate_qparams()[0].item() == up  # before the error pass: rounded up
    a_obs.start_mse()
    for c in chunks:
        a_obs(torch.from_numpy(c))
    a_obs.finish_mse()
    assert a_obs.calculate_qparams()[0].item() == best and a_obs.max_val.item() == 5.0
    # the PTQ twin's rule on the same values
    assert 2.0 ** best_offset(offset_errors(x, up, -127, 127)) * up == best


def test_frozen_pow2_weight_scale_does_not_follow_weights_trained_after_the_freeze():
    """Observers freeze mid-run and the weights keep training in place (the optimiser's ``add_``): the converted
    graph must quantize with the exponent the training forward used from the freeze on, not one chosen on the
    later weights (the mse rule once read an alias of the parameter: torch and onnxruntime then differed by 1.2 %
    ESA in position after fine-tuning at lr 1e-4)."""
    x = _outlier_data()
    best = _brute_force_pow2(x)
    w = torch.nn.Parameter(torch.from_numpy(x.copy()))
    w_obs = WeightObserver(quant_min=-127, quant_max=127, dtype=torch.int8, qscheme=torch.per_tensor_symmetric,
                           pow2=True, pow2_rounding="mse")  # fmt: skip
    w_obs(w)  # the last forward before the freeze
    with torch.no_grad():
        w.mul_(8.0).clamp_(-5.0, 5.0)  # steps after the freeze: the brute-force best of these weights is another
    assert _brute_force_pow2(w.detach().numpy()) != best
    assert w_obs.calculate_qparams()[0].item() == best


SCHEMES = {
    "per_channel": QatScheme(weights="per_channel", keep_float=["features.0.0"]),
    "per_tensor": QatScheme(weights="per_tensor"),
    "pow2": QatScheme(weights="per_tensor", activations="int8", pow2=True),
    "pow2_learned": QatScheme(weights="per_tensor", activations="int8", pow2=True, learn_scales="activations"),
}


@pytest.fixture(scope="module", params=list(SCHEMES))
def qat_artifact(request, tmp_path_factory):
    """Prepare, calibrate, take two SGD steps, convert and export the tiny model for one scheme."""
    torch.manual_seed(0)
    scheme = SCHEMES[request.param]
    prepared, _ = prepare_qat_model(_tiny_model(), scheme, (H, W))
    calibrate(prepared, _batches(2))
    opt = torch.optim.SGD(prepared.parameters(), lr=1e-2)
    for x in _batches(2, seed=1):
        pos, ori = prepared(torch.from_numpy(x))
        (pos.square().mean() + ori.logsumexp(1).mean()).backward()
        opt.step()
        opt.zero_grad()
    converted = convert(prepared)
    path = tmp_path_factory.mktemp(request.param) / "model_qat.onnx"
    export_qdq(converted, _meta(), path)
    return {"name": request.param, "scheme": scheme, "prepared": prepared, "converted": converted, "path": path}


@pytest.mark.slow
@pytest.mark.xdist_group("qat_artifact")  # one worker builds the module fixture's four artifacts
def test_onnx_artifact_matches_converted_torch_pose_by_pose(qat_artifact):
    x = _batches(1, seed=5, bs=6)[0]
    with torch.no_grad():
        t_pos, t_ori = qat_artifact["converted"](torch.from_numpy(x))
        f_pos, f_ori = qat_artifact["prepared"](torch.from_numpy(x))
    sess = ort.InferenceSession(str(qat_artifact["path"]), providers=["CPUExecutionProvider"])
    o_pos, o_ori = sess.run(["pos", "ori"], {"image": x})
    assert o_pos.shape == (6, 3) and o_ori.shape == (6, 4**3)
    np.testing.assert_allclose(o_pos, t_pos.numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(o_ori, t_ori.numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(f_ori.numpy(), t_ori.numpy(), rtol=0, atol=1e-5)  # fake quant == converted
    bins = _tiny_model().bins
    q_o, q_t = decode_orientation(torch.from_numpy(o_ori), bins), decode_orientation(t_ori, bins)
    angle = 2 * torch.rad2deg(torch.arccos((q_o * q_t).sum(1).abs().clamp(max=1.0)))
    assert angle.max().item() < 1e-2
    np.testing.assert_allclose(
        decode_position(torch.from_numpy(o_pos), "uv_logz").numpy(), decode_position(t_pos, "uv_logz").numpy(), 1e-5
    )


@pytest.mark.parametrize("activations", ["int8", "uint8"])
def test_fake_quant_saturates_where_onnx_quantizelinear_does(activations):
    """Where a value clips, the fake quantizer must give the code ONNX QuantizeLinear gives (int8: -128 and 127, not
    -127): the reference is onnxruntime running one QuantizeLinear -> DequantizeLinear pair with the same scale."""
    from onnx import TensorProto, helper

    from murso_edge.qat.quantizer import activation_spec

    scheme = QatScheme(weights="per_tensor", activations=activations, pow2=activations == "int8")
    fq = activation_spec(scheme).observer_or_fake_quant_ctr()
    fq.activation_post_process.calibrating = False
    fq(torch.tensor([-3.0, 3.0]))  # range [-3, 3]
    fq.disable_observer()
    x = np.array([-1000.0, -3.05, -0.3, 0.0, 0.7, 2.99, 1000.0], np.float32)
    got = fq(torch.from_numpy(x)).numpy()
    dt = TensorProto.INT8 if activations == "int8" else TensorProto.UINT8
    nodes = [
        helper.make_node("QuantizeLinear", ["x", "s", "z"], ["q"]),
        helper.make_node("DequantizeLinear", ["q", "s", "z"], ["y"]),
    ]
    inits = [helper.make_tensor("s", TensorProto.FLOAT, [], [fq.scale.item()]),
             helper.make_tensor("z", dt, [], [int(fq.zero_point.item())])]  # fmt: skip
    g = helper.make_graph(nodes, "qdq", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [7])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [7])], inits)  # fmt: skip
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    (want,) = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})
    np.testing.assert_array_equal(got, want)


@pytest.mark.slow
@pytest.mark.xdist_group("qat_artifact")  # one worker builds the module fixture's four artifacts
def test_artifact_is_what_its_scheme_claims(qat_artifact):
    d = describe_qdq(qat_artifact["path"])
    name = qat_artifact["name"]
    proto = onnx.load(str(qat_artifact["path"]))
    assert [i.name for i in proto.graph.input] == ["image"] and [o.name for o in proto.graph.output] == ["pos", "ori"]
    assert proto.graph.input[0].type.tensor_type.shape.dim[0].dim_param  # dynamic batch
    assert d["ops"].get("Conv") == N_CONV and d["ops"].get("Gemm") == N_LINEAR
    pow2 = name.startswith("pow2")
    assert d["ops"].get("BatchNormalization") is None and d["ops"].get("Clip") == (35 if pow2 else None)
    assert all(layer["int8"] for layer in d["layers"] if layer["node"] != STEM)
    assert scoped_name("features.0.0", "Conv") == STEM
    heads = [layer for layer in d["layers"] if layer["op"] == "Gemm"]
    assert [h["output_quantized"] for h in heads] == [False, False]
    if name == "per_channel":
        assert d["float_layers"] == [STEM] and d["per_channel_weights"] and not d["weight_scales_scalar"]
        return
    assert d["float_layers"] == [] and d["weight_scales_scalar"] and d["per_channel_weights"] == []
    if pow2:
        assert d["all_pow2"] and d["not_pow2"] == [] and d["activation_dtypes"] == ["int8"]
        assert {s["zero_point"] for s in d["scales"] if s["role"] == "activation"} == {0}
    else:
        assert not d["all_pow2"] and d["activation_dtypes"] == ["uint8"]


@pytest.mark.slow
@pytest.mark.xdist_group("qat_artifact")  # re-exports the module fixture's converted model: no second preparation
@pytest.mark.parametrize("qat_artifact", ["per_tensor"], indirect=True)
def test_export_is_deterministic(tmp_path, qat_artifact):
    again = tmp_path / "again.onnx"
    export_qdq(qat_artifact["converted"], _meta(), again)
    assert again.read_bytes() == qat_artifact["path"].read_bytes()


def _ptq_model(tmp_path, per_channel: bool, keep_float: list[str]):
    from onnxruntime.quantization import CalibrationDataReader

    from murso_edge.compress.ptq import quantize_int8
    from murso_edge.compress.recipe_v1 import QuantizeSettings
    from murso_edge.export.onnx_graph import export_onnx, prune_unused, save_onnx_atomic

    torch.manual_seed(3)
    model = MobileURSONet(bins=4, position_encoding="uv_logz").eval()
    with torch.no_grad():  # give the untrained network non-trivial, unequal biases and head outputs
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.bias.uniform_(-0.5, 0.5)
    fp32 = tmp_path / "fp32.onnx"
    save_onnx_atomic(prune_unused(export_onnx(deployable_float(model), _meta())), fp32)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(_batches(3))

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {"image": x}

    out = tmp_path / "int8.onnx"
    settings = QuantizeSettings(
        weights={"per_channel": per_channel}, activations={"dtype": "int8", "symmetric": True}, keep_float=keep_float
    )
    quantize_int8(fp32, out, Reader(), settings)
    return onnx.load(str(out))


def test_pow2_rounding_of_a_ptq_model_keeps_scales_consistent(tmp_path):
    proto = _ptq_model(tmp_path, per_channel=False, keep_float=[])
    before = describe_proto(proto)
    assert not before["all_pow2"] and before["float_layers"] == []
    x = _batches(1, seed=9, bs=4)[0]
    ref = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"image": x})
    old_w = {s["node"]: s["scale"] for s in before["scales"] if s["role"] == "weight"}
    rounded, counts = round_qdq_scales_pow2(proto)
    onnx.checker.check_model(rounded)
    after = describe_proto(rounded)
    assert after["all_pow2"] and after["weight_scales_scalar"] and after["float_layers"] == []
    assert counts["weights"] == counts["biases"] == N_CONV + N_LINEAR
    new_w = {s["node"]: s["scale"] for s in after["scales"] if s["role"] == "weight"}
    assert all(old_w[k] <= new_w[k] < 2 * old_w[k] for k in old_w)  # rounded up, by less than a factor 2
    # every int32 bias scale is again the accumulator's scale s_in * s_w of its layer
    g = rounded.graph
    inits = {i.name: onnx.numpy_helper.to_array(i) for i in g.initializer}
    prod = {o: n for n in g.node for o in n.output}
    for layer in [n for n in g.node if n.op_type in ("Conv", "Gemm")]:
        s_in, s_w, s_b = (inits[prod[i].input[1]].reshape(-1) for i in layer.input[:3])
        assert s_in.size == s_w.size == s_b.size == 1 and s_b[0] == s_in[0] * s_w[0], layer.name
    out = ort.InferenceSession(rounded.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"image": x})
    for a, b in zip(ref, out):  # coarser grids, same network: outputs move by a fraction of their spread
        assert np.abs(a - b).max() < 0.5 * (np.abs(a).max() + 1e-6)


def test_pow2_mse_rounding_of_a_ptq_model_uses_calibration_images_and_stays_pow2(tmp_path):
    proto = _ptq_model(tmp_path, per_channel=False, keep_float=[])
    x = _batches(1, seed=9, bs=4)[0]
    with pytest.raises(ValueError, match="calibration"):
        round_qdq_scales_pow2(onnx.ModelProto.FromString(proto.SerializeToString()), "mse")
    up, _ = round_qdq_scales_pow2(onnx.ModelProto.FromString(proto.SerializeToString()), "up")
    rounded, counts = round_qdq_scales_pow2(proto, "mse", _batches(3))
    onnx.checker.check_model(rounded)
    after = describe_proto(rounded)
    assert after["all_pow2"] and after["weight_scales_scalar"] and after["float_layers"] == []
    assert sum(counts["activation_offsets"].values()) == counts["activations"]
    up_s = {s["node"]: s["scale"] for s in describe_proto(up)["scales"]}
    mse_s = {s["node"]: s["scale"] for s in after["scales"]}
    assert all(mse_s[k] <= up_s[k] for k in up_s if k in mse_s)  # never coarser than rounding up
    out = ort.InferenceSession(rounded.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"image": x})
    assert all(np.isfinite(o).all() for o in out)


def test_describe_qdq_reports_float_layers_and_per_channel_scales(tmp_path):
    d = describe_proto(_ptq_model(tmp_path, per_channel=True, keep_float=["features.0.0"]))
    assert d["float_layers"] == [STEM]
    assert not d["weight_scales_scalar"] and len(d["per_channel_weights"]) == N_CONV + N_LINEAR - 1


@pytest.mark.slow
def test_qat_stage_writes_a_candidate_with_torch_parity(tiny_checkpoint, tmp_path):
    from murso_edge.data.sources import open_dataset
    from murso_edge.evaluate import evaluate_predictor, torch_predictor
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.pipeline.base import StageContext
    from murso_edge.precision import INT8_POW2
    from murso_edge.qat.stage import QatSettings, run_qat
    from murso_edge.runtime.ort import OrtPosePredictor

    model, meta = load_checkpoint(tiny_checkpoint)
    ev, cal = open_dataset("synthetic", "test", meta, 8), open_dataset("synthetic", "calib", meta, 8)

    def ev_torch(m, label):
        return evaluate_predictor(torch_predictor(m), ev, meta.preprocessing, 8)[0]

    def ev_onnx(p, label):
        return evaluate_predictor(OrtPosePredictor(p), ev, meta.preprocessing, 8)[0]

    ctx = StageContext(
        meta=meta, seed=0, stage_dir=tmp_path, baseline=model, eval_data=ev, eval_batch_size=8,
        calibration_data=cal, evaluate_torch=ev_torch, evaluate_onnx=ev_onnx,
    )  # fmt: skip
    cfg = QatSettings.model_validate(
        {
            "name": "qat-pow2",
            "scheme": {"weights": "per_tensor", "activations": "int8", "pow2": True, "learn_scales": "activations"},
            "images": 16,
            "batch_size": 8,
            "freeze_observers_after_images": 8,
            "keep_best": {"every_images": 400, "val_images": 24},
            "exponent_search": {"images": 8},
        }
    )
    before = {k: v.clone() for k, v in model.state_dict().items()}
    out = run_qat(cfg, model, ctx)
    assert out.changed is False and out.model is model
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # working model untouched
    (cand,) = out.candidates
    assert cand.path == tmp_path / "model_qat-pow2.onnx" and cand.precision == INT8_POW2
    assert out.details["images"] == 16 and out.details["observers_frozen_at"] == 8
    assert out.details["artifact"]["all_pow2"] and out.details["artifact"]["float_layers"] == []
    es = out.details["exponent_search"]  # every learned activation exponent tried one step either side
    assert es["quantizers"] == out.details["learned_scales"]["quantizers"] > 0 and es["images"] == 8
    assert es["evaluations"] >= 1 + 2 * es["quantizers"] and es["loss_after"] <= es["loss_before"]
    onnx_esa = ev_onnx(cand.path, "")["esa"]
    assert abs(onnx_esa - cand.torch_metrics["esa"]) <= 0.005 * cand.torch_metrics["esa"]
    # keep_best: scored before fine-tuning (0 images) and at the end; the artifact is the best state on validation
    kb = out.details["keep_best"]
    scores = dict(kb["val_esa"])
    assert set(scores) == {0, 16} and scores[kb["kept_images"]] == min(scores.values())
    val = open_dataset("synthetic", "val", meta, kb["val_images"])
    val_onnx = evaluate_predictor(OrtPosePredictor(cand.path), val, meta.preprocessing, 8)[0]["esa"]
    assert abs(val_onnx - scores[kb["kept_images"]]) <= 0.005 * scores[kb["kept_images"]]


def test_qat_settings_refuse_batchnorm_freezing_and_recipes_parse():
    from pydantic import ValidationError

    from murso_edge.pipeline.recipe import load_recipe
    from murso_edge.qat.stage import QatSettings

    with pytest.raises(ValidationError, match="folds BatchNorm"):
        QatSettings(freeze_bn_after_images=0)
    with pytest.raises(ValidationError, match="learn_scales is off"):
        QatSettings(scale_lr=1e-3)
    with pytest.raises(ValidationError, match="exponent_search: needs scheme.pow2"):
        QatSettings(exponent_search={}, scheme={"learn_scales": "activations"})
    assert QatSettings(scale_lr=1e-3, scheme={"learn_scales": "activations"}).scale_lr == 1e-3
    for name, weights, pow2 in [("qat-int8", "per_channel", False), ("qat-int8-per-tensor", "per_tensor", False),
                                ("qat-int8-pow2", "per_tensor", True)]:  # fmt: skip
        recipe = load_recipe(RECIPES / f"{name}.yaml")
        qat = [s for s in recipe.stages if s.kind == "qat"]
        ptq = [s for s in recipe.stages if s.kind == "ptq"]
        assert len(qat) == 1 and ptq, name  # each recipe compares QAT with the PTQ of the same scheme
        assert (qat[0].scheme.weights, qat[0].scheme.pow2) == (weights, pow2)
        assert all(p.weights.per_channel == (weights == "per_channel") for p in ptq)
        assert all(p.power_of_two == pow2 for p in ptq)


@pytest.mark.slow
def test_qat_under_torchrun_two_gloo_ranks_end_with_identical_weights(tiny_checkpoint, tmp_path):
    """`torchrun --nproc_per_node 2 -m murso_edge.cli.main quantize` with a qat (learned scales, weight averaging
    and the margin term on) and a finetune stage: both ranks train (DistributedDataParallel over gloo, each its own
    shard), gather their weight checksums, and agree; rank 0 alone writes the output (one report, the QAT
    artifact, no scratch left by rank 1)."""
    import json
    import socket
    import subprocess
    import sys

    import yaml

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cal = tmp_path / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    train = {"images": 16, "batch_size": 4, "optim": {"lr": 1e-4}}
    recipe = {
        "format_version": 2,
        "model": {"path": str(tiny_checkpoint)},
        "eval": {"n": 8},
        "calibration": str(cal),
        "stages": [
            {"kind": "fold_bn"},
            {"kind": "ptq", "name": "ptq"},
            {
                "kind": "qat",
                "name": "qat",
                "scheme": {"weights": "per_tensor", "learn_scales": "activations"},
                **train,
                "freeze_observers_after_images": 8,
                "average": {"start_images": 8},
                "distill": {"margin_weight": 1.0, "label_weight": 0.0},
            },
            {"kind": "finetune", **train},
        ],
        "output": str(tmp_path / "out"),
        "final": "ptq",  # not the last candidate: the report's top level describes the one the recipe names
    }
    rec = tmp_path / "r.yaml"
    rec.write_text(yaml.safe_dump(recipe))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(port), "-m", "murso_edge.cli.main", "quantize", "--recipe", str(rec)]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    stages = {s["kind"]: s for s in report["stages"]}
    for kind in ("qat", "finetune"):
        d = stages[kind]["details"]["distributed"]
        assert d["world_size"] == 2 and d["backend"] == "gloo", kind
        sums = d["rank_weight_sha256"]
        assert len(sums) == 2 and sums[0] == sums[1], kind
        assert stages[kind]["details"]["images"] == 16  # 2 steps of 2 ranks x 4 images
    assert stages["qat"]["details"]["learned_scales"]["quantizers"] > 0  # in the checksums: log2 scales are weights
    # weights averaged on every rank alike: the state after step 1 (8 images) and the final one
    assert stages["qat"]["details"]["average"] == {"method": "ema", "from_images": 8, "averaged_states": 2,
                                                   "decay": 0.98}  # fmt: skip
    assert {"ptq", "qat", "fp32"} <= set(report["candidates"])
    assert report["final"] == "ptq" and report["esa"] == report["candidates"]["ptq"]["metrics"]["esa"]
    assert sorted(x.name for x in (tmp_path / "out").iterdir() if x.suffix == ".onnx") == [
        "model_fp32.onnx",
        "model_ptq.onnx",
        "model_qat.onnx",
    ]


@pytest.mark.slow
def test_fake_quant_trains_the_int32_bias_the_artifact_carries():
    """PT2E leaves biases float while training and rounds them to int32 (scale s_in * s_w) only at convert; with
    non-zero biases that step made the fake-quantized model and the artifact disagree. Here the training forward
    uses the int32 bias: each bias quantizer's output is round(b / (s_in s_w)) * s_in s_w, computed by hand from
    its input and weight quantizers' scales, and the prepared graph computes what the converted one does."""
    from murso_edge.qat.prepare import BiasFakeQuantize

    torch.manual_seed(3)
    model = MobileURSONet(bins=4, position_encoding="uv_logz").eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.bias.uniform_(-0.5, 0.5)
    prepared, _ = prepare_qat_model(model, QatScheme(weights="per_tensor"), (H, W))
    calibrate(prepared, _batches(2))
    converted = convert(prepared)  # freezes the observers, as the qat stage does before scoring
    bias_fqs = [m for m in prepared.modules() if isinstance(m, BiasFakeQuantize)]
    assert len(bias_fqs) == N_CONV + N_LINEAR
    checked = 0
    for node in prepared.graph.nodes:
        mod = getattr(prepared, str(node.target), None) if node.op == "call_module" else None
        if not isinstance(mod, BiasFakeQuantize):
            continue
        b = prepared.get_parameter(str(node.args[0].target))
        act, w = mod.obs_or_fqs
        # in float32, as the artifact stores the scale and onnxruntime's QuantizeLinear computes: round(b / s) * s
        s = np.float32(act.scale.reshape(-1)[0].item()) * np.float32(w.scale.reshape(-1)[0].item())
        want = np.round(b.detach().numpy() / s) * s
        np.testing.assert_allclose(mod(b).detach().numpy(), want, rtol=0, atol=1e-7)
        checked += 1
    assert checked == len(bias_fqs)
    x = torch.from_numpy(_batches(1, seed=5, bs=6)[0])
    with torch.no_grad():
        f_pos, f_ori = prepared(x)
        t_pos, t_ori = converted(x)
    # per image: the two graphs sum in different orders (and differently at 1 and 2 torch threads), so an activation
    # that lies on a rounding boundary may round the other way in one of them: one image of the six may differ by a
    # few output steps (seen: 2.9e-3 at 1 thread); the others agree to 1e-4
    diff = np.maximum(np.abs(f_pos - t_pos).amax(dim=1).numpy(), np.abs(f_ori - t_ori).amax(dim=1).numpy())
    assert (diff > 1e-4).sum() <= 1 and diff.max() < 1e-2, diff


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only machine's answers")
def test_finetune_device_on_a_machine_without_gpu():
    from murso_edge.errors import UserError
    from murso_edge.train.finetune import resolve_device

    assert resolve_device("cpu") == "cpu" and resolve_device("auto") == "cpu"
    with pytest.raises(UserError, match="field 'device'"):
        resolve_device("cuda")
