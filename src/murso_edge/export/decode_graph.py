"""Pose decoding as ONNX operators, appended to a (QDQ int8) graph so the deployed model maps image -> pose.

Orientation: ``w = softmax(logits)``; ``M = sum_i w_i h_i h_i^T`` is one MatMul with the precomputed (K, 16)
outer products; its dominant eigenvector (Markley averaging) comes from repeated squaring,
``M <- M M / trace(M M)`` (``SQUARINGS`` times = 2^SQUARINGS power iterations, plain MatMuls), then ``M v`` for
two fixed generic vectors, keeping the longer result (both cannot be near-orthogonal to the answer), normalised
and with a non-negative scalar part. Position: ``xyz`` passes through; ``uv_logz`` becomes
``(u z, v z, z)`` with ``z = exp(clip(c, -5, 6))``, as :func:`murso_edge.model.ursonet.decode_position`.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from murso_edge.model.orientation import OrientationBins

SQUARINGS = 12  # 4096 power iterations: eigen-gaps down to lambda2/lambda1 = 0.997 converge to < 1e-5
PROBE_VECTORS = np.array([[0.5377, 0.1834, -0.2259, 0.8622], [-0.4336, 0.3426, 0.7578, 0.3714]], np.float32)


def _const(name: str, arr: np.ndarray) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(arr), name)


def append_decoding(
    proto: onnx.ModelProto, bins: OrientationBins | int | None, position_encoding: str
) -> onnx.ModelProto:
    """Return a copy of ``proto`` whose outputs are ``position`` (B, 3) and ``quaternion`` (B, 4).

    ``bins`` is the head's :class:`OrientationBins` (a pruned head's kept bins only) or a bin count for a full grid.
    """
    m = onnx.ModelProto.FromString(proto.SerializeToString())
    g = m.graph
    nodes, inits = [], []

    def node(op, inputs, outputs, **attrs):
        nodes.append(helper.make_node(op, inputs, outputs, name=f"/decode/{outputs[0]}", **attrs))
        return outputs[0]

    # --- orientation
    if bins is None:
        q = node("LpNormalization", ["ori"], ["dec_q_raw"], axis=1, p=2)
    else:
        ob = bins if isinstance(bins, OrientationBins) else OrientationBins(bins)
        h = ob.quaternions.astype(np.float64)
        outer = (h[:, :, None] * h[:, None, :]).reshape(-1, 16).astype(np.float32)
        inits += [
            _const("dec_outer", outer),
            _const("dec_shape_b44", np.array([-1, 4, 4], np.int64)),
            _const("dec_probe", PROBE_VECTORS.T.copy()),
        ]
        w = node("Softmax", ["ori"], ["dec_w"], axis=1)
        mat = node("Reshape", [node("MatMul", [w, "dec_outer"], ["dec_m16"]), "dec_shape_b44"], ["dec_m0"])
        cur = mat
        for k in range(SQUARINGS):
            sq = node("MatMul", [cur, cur], [f"dec_sq{k}"])
            tr = node(
                "ReduceSum", [node("Mul", [sq, "dec_eye"], [f"dec_diag{k}"]), "dec_axes12"], [f"dec_tr{k}"], keepdims=1
            )
            cur = node("Div", [sq, tr], [f"dec_m{k + 1}"])
        inits += [_const("dec_eye", np.eye(4, dtype=np.float32)[None]), _const("dec_axes12", np.array([1, 2]))]
        v = node("MatMul", [cur, "dec_probe"], ["dec_v2"])  # (B, 4, 2): two candidate vectors
        opset = next(o.version for o in m.opset_import if o.domain in ("", "ai.onnx"))
        if opset >= 18:  # ReduceL2's axes became an input in opset 18 (the dynamo-exported QAT graphs)
            inits.append(_const("dec_axes1", np.array([1])))
            norms = node("ReduceL2", [v, "dec_axes1"], ["dec_vn"], keepdims=1)  # (B, 1, 2)
        else:
            norms = node("ReduceL2", [v], ["dec_vn"], axes=[1], keepdims=1)  # (B, 1, 2); an attribute in opset 17
        n0 = node("Gather", [norms, "dec_idx0_s"], ["dec_n0"], axis=2)
        n1 = node("Gather", [norms, "dec_idx1_s"], ["dec_n1"], axis=2)
        v0 = node("Gather", [v, "dec_idx0_s"], ["dec_v0"], axis=2)
        v1 = node("Gather", [v, "dec_idx1_s"], ["dec_v1"], axis=2)
        inits += [_const("dec_idx0_s", np.array(0)), _const("dec_idx1_s", np.array(1))]
        best = node("Where", [node("GreaterOrEqual", [n0, n1], ["dec_ge"]), v0, v1], ["dec_vbest"])  # (B, 4)
        q = node("LpNormalization", [best], ["dec_q_raw"], axis=1, p=2)
    inits += [
        _const("dec_zero", np.array(0.0, np.float32)),
        _const("dec_col0", np.array([0])),
        _const("dec_col1", np.array([1])),
    ]
    qw = node("Slice", [q, "dec_col0", "dec_col1", "dec_col1"], ["dec_qw"])  # q[:, 0:1]
    neg = node("Less", [qw, "dec_zero"], ["dec_neg"])
    node("Where", [neg, node("Neg", [q], ["dec_qneg"]), q], ["quaternion"])

    # --- position
    if position_encoding == "xyz":
        node("Identity", ["pos"], ["position"])
    else:
        inits += [
            _const("dec_c2", np.array([2])),
            _const("dec_c3", np.array([3])),
            _const("dec_zmin", np.array(-5.0, np.float32)),
            _const("dec_zmax", np.array(6.0, np.float32)),
        ]
        uv = node("Slice", ["pos", "dec_col0", "dec_c2", "dec_col1"], ["dec_uv"])
        c = node("Slice", ["pos", "dec_c2", "dec_c3", "dec_col1"], ["dec_c"])
        z = node("Exp", [node("Clip", [c, "dec_zmin", "dec_zmax"], ["dec_cclip"])], ["dec_z"])
        node("Concat", [node("Mul", [uv, z], ["dec_xy"]), z], ["position"], axis=1)

    g.node.extend(nodes)
    g.initializer.extend(inits)
    del g.output[:]
    g.output.extend(
        [
            helper.make_tensor_value_info("position", TensorProto.FLOAT, ["batch", 3]),
            helper.make_tensor_value_info("quaternion", TensorProto.FLOAT, ["batch", 4]),
        ]
    )
    onnx.checker.check_model(m)
    return m
