"""A PT2E quantizer that puts fake quantization exactly where murso-edge's deployed QDQ graph quantizes.

The deployed int8 graph (onnxruntime QDQ, see compress/ptq.py) quantizes: the input of every Conv and Gemm, their
weights (int8 symmetric) and biases (int32, scale s_in * s_w), the output of every Conv after its fused ReLU6
(``hardtanh(0, 6)`` in the exported aten graph; ``Clip`` in ONNX, absorbed by the QuantizeLinear), the output of
every residual Add, the global average pool's output (own scale), Flatten sharing that scale, and it leaves the
heads' Gemm outputs (the pose itself) in float. Anything else (a quantized BatchNorm output, a Q/DQ between a
Conv and its ReLU6) would train a network that is not the one deployed.

The quantizer walks the exported aten graph (``torch.export.export(model).module()``), so it relies on op
identities, not module names; ``keep_float`` alone reads ``nn_module_stack`` to find a module path.

Example::

    >>> gm = torch.export.export(model, (x,)).module()             # doctest: +SKIP
    >>> gm = prepare_qat_pt2e(gm, MursoQuantizer(QatScheme(weights="per_tensor")))  # doctest: +SKIP
"""

from __future__ import annotations

import fnmatch
from functools import partial

import torch
from torch.fx import GraphModule, Node
from torchao.quantization.pt2e import FakeQuantize
from torchao.quantization.pt2e.quantizer import (
    DerivedQuantizationSpec,
    QuantizationAnnotation,
    QuantizationSpec,
    Quantizer,
    SharedQuantizationSpec,
)
from torchao.quantization.pt2e.quantizer.quantizer import Q_ANNOTATION_KEY

from murso_edge.errors import UserError
from murso_edge.qat.learned import LearnedScaleFakeQuantize
from murso_edge.qat.observers import ActivationObserver, PerChannelWeightObserver, WeightObserver
from murso_edge.qat.scheme import QatScheme

aten = torch.ops.aten
CONV_OPS = {aten.conv2d.default}
LINEAR_OPS = {aten.linear.default}
BN_OPS = {aten.batch_norm.default, aten._native_batch_norm_legit_no_training.default}
ACT_OPS = {aten.hardtanh.default, aten.hardtanh_.default, aten.relu.default, aten.relu_.default}
ADD_OPS = {aten.add.Tensor}
POOL_OPS = {aten.adaptive_avg_pool2d.default, aten.mean.dim}
# ops that move values without changing them: their output shares their input's quantization
PASS_OPS = {aten.flatten.using_ints, aten.view.default, aten.reshape.default, aten.dropout.default}


def activation_spec(scheme: QatScheme, qrange: tuple[int, int] | None = None) -> QuantizationSpec:
    qmin, qmax = qrange or scheme.act_range
    sym = scheme.activations == "int8"
    fq = LearnedScaleFakeQuantize if scheme.learn_scales in ("activations", "all") else FakeQuantize
    ctr = fq.with_args(
        observer=partial(ActivationObserver, pow2=scheme.pow2, pow2_rounding=scheme.pow2_rounding),
        quant_min=qmin,
        quant_max=qmax,
        dtype=scheme.act_dtype,
        qscheme=torch.per_tensor_symmetric if sym else torch.per_tensor_affine,
    )
    return QuantizationSpec(
        dtype=scheme.act_dtype,
        observer_or_fake_quant_ctr=ctr,
        quant_min=qmin,
        quant_max=qmax,
        qscheme=torch.per_tensor_symmetric if sym else torch.per_tensor_affine,
    )


def weight_spec(scheme: QatScheme, qrange: tuple[int, int] = (-127, 127)) -> QuantizationSpec:
    qmin, qmax = qrange
    per_channel = scheme.weights == "per_channel"
    qscheme = torch.per_channel_symmetric if per_channel else torch.per_tensor_symmetric
    obs = PerChannelWeightObserver if per_channel else WeightObserver
    kwargs = {"ch_axis": 0} if per_channel else {}
    fq = LearnedScaleFakeQuantize if scheme.learn_scales == "all" else FakeQuantize
    ctr = fq.with_args(
        observer=partial(obs, pow2=scheme.pow2, pow2_rounding=scheme.pow2_rounding),
        quant_min=qmin,
        quant_max=qmax,
        dtype=torch.int8,
        qscheme=qscheme,
        **kwargs,
    )
    return QuantizationSpec(
        dtype=torch.int8,
        observer_or_fake_quant_ctr=ctr,
        quant_min=qmin,
        quant_max=qmax,
        qscheme=qscheme,
        ch_axis=0 if per_channel else None,
    )


def _bias_qparams(obs_or_fqs: list) -> tuple[torch.Tensor, torch.Tensor]:
    """int32 bias scale = input scale x weight scale (per channel when the weights are), zero point 0: the
    integer accumulator's own scale, as onnxruntime and integer accelerators require."""
    act, w = obs_or_fqs
    s_in = act.calculate_qparams()[0].reshape(-1)[:1]
    s_w = w.calculate_qparams()[0].reshape(-1)
    scale = (s_in * s_w).to(torch.float32)
    return scale, torch.zeros_like(scale, dtype=torch.int32)


def bias_spec(scheme: QatScheme, x: Node, w: Node, op: Node) -> DerivedQuantizationSpec:
    per_channel = scheme.weights == "per_channel"
    return DerivedQuantizationSpec(
        derived_from=[(x, op), (w, op)],
        derive_qparams_fn=_bias_qparams,
        dtype=torch.int32,
        quant_min=-(2**31),
        quant_max=2**31 - 1,
        qscheme=torch.per_channel_symmetric if per_channel else torch.per_tensor_symmetric,
        ch_axis=0 if per_channel else None,
    )


def module_path(node: Node) -> str:
    """The innermost module path of a node (``features.0.0`` for the stem conv), from torch.export's metadata."""
    stack = node.meta.get("nn_module_stack") or {}
    if not stack:
        return ""
    return str(list(stack.values())[-1][0])


def _annotated(node: Node) -> bool:
    ann = node.meta.get(Q_ANNOTATION_KEY)
    return bool(ann is not None and ann._annotated)


def _mark(node: Node, inputs: dict | None = None, output=None) -> None:
    node.meta[Q_ANNOTATION_KEY] = QuantizationAnnotation(
        input_qspec_map=inputs or {}, output_qspec=output, _annotated=True
    )


def _single_user(node: Node, ops: set) -> Node | None:
    users = list(node.users)
    if len(users) == 1 and users[0].op == "call_function" and users[0].target in ops:
        return users[0]
    return None


class MursoQuantizer(Quantizer):
    """Annotates Conv(+BN)(+ReLU6), residual Add, global pooling, Flatten and Linear for ``scheme``.

    After :meth:`annotate`, ``self.quantized`` lists the module paths of the Conv/Linear layers that run in int8
    and ``self.float_layers`` the ones left float by ``keep_float``.
    """

    def __init__(self, scheme: QatScheme) -> None:
        super().__init__()
        self.scheme = scheme
        self.act = activation_spec(scheme)
        self.weight = weight_spec(scheme)
        self.quantized: list[str] = []
        self.float_layers: list[str] = []
        self.bits: dict[str, tuple[int, int]] = {}  # quantized layer -> (weight bits, input bits)
        self._narrow: dict[tuple[str, tuple[int, int]], QuantizationSpec] = {}

    def _spec(self, what: str, qrange: tuple[int, int]) -> QuantizationSpec:
        """One spec object per (kind, range), so layers of equal bits share their fake quantizer's class."""
        key = (what, qrange)
        if key not in self._narrow:
            make = weight_spec if what == "weight" else activation_spec
            self._narrow[key] = make(self.scheme, qrange)
        return self._narrow[key]

    def _keep_float(self, node: Node) -> bool:
        path = module_path(node)
        return any(fnmatch.fnmatchcase(path, p) for p in self.scheme.keep_float)

    def annotate(self, model: GraphModule) -> GraphModule:
        self.quantized, self.float_layers, self.bits = [], [], {}
        for node in model.graph.nodes:
            if node.op != "call_function" or _annotated(node):
                continue
            if node.target in CONV_OPS or node.target in LINEAR_OPS:
                self._annotate_layer(node)
        for node in model.graph.nodes:
            if node.op != "call_function" or _annotated(node):
                continue
            if node.target in ADD_OPS and all(isinstance(a, Node) for a in node.args[:2]):
                _mark(node, {node.args[0]: self.act, node.args[1]: self.act}, self.act)
            elif node.target in POOL_OPS:
                _mark(node, {node.args[0]: self.act}, self.act)
            elif node.target in PASS_OPS and isinstance(node.args[0], Node) and self._quantized_value(node.args[0]):
                src = node.args[0]
                _mark(node, {src: self.act}, SharedQuantizationSpec((src, node)))
        return model

    def _quantized_value(self, node: Node) -> bool:
        """Whether ``node``'s output carries a quantized value (so a pass-through op after it should share it)."""
        ann = node.meta.get(Q_ANNOTATION_KEY)
        return bool(ann is not None and ann.output_qspec is not None)

    def _annotate_layer(self, node: Node) -> None:
        path = module_path(node)
        if self._keep_float(node):
            self.float_layers.append(path)
            return
        x, w = node.args[0], node.args[1]
        b = node.args[2] if len(node.args) > 2 else None
        bits = self.scheme.bits_of(path)
        act = self.act if bits[1] == 8 else self._spec("act", self.scheme.input_range(path))
        weight = self.weight if bits[0] == 8 else self._spec("weight", self.scheme.weight_range(path))
        inputs: dict = {x: act, w: weight}
        if isinstance(b, Node):
            inputs[b] = bias_spec(self.scheme, x, w, node)
        is_linear = node.target in LINEAR_OPS
        # The quantized value is the one after the fused BatchNorm / ReLU6, never between them.
        chain = [node]
        if not is_linear:
            nxt = _single_user(node, BN_OPS)
            if nxt is not None:
                chain.append(nxt)
            nxt = _single_user(chain[-1], ACT_OPS)
            if nxt is not None:
                chain.append(nxt)
        out = None if (is_linear and self.scheme.float_head_outputs) else self.act
        _mark(node, inputs, out if len(chain) == 1 else None)
        for mid in chain[1:-1]:
            _mark(mid)
        if len(chain) > 1:
            _mark(chain[-1], None, out)
        self.quantized.append(path)
        self.bits[path] = bits

    def validate(self, model: GraphModule) -> None:
        """Every Conv/Linear is either int8 or listed in ``keep_float``; a pattern that matches nothing is an error."""
        for node in model.graph.nodes:
            layer = node.op == "call_function" and node.target in CONV_OPS | LINEAR_OPS
            if layer and not _annotated(node) and not self._keep_float(node):
                raise ValueError(f"layer {module_path(node)!r} ({node.name}) was left unannotated")
        for pat in self.scheme.keep_float:
            if not any(fnmatch.fnmatchcase(p, pat) for p in self.float_layers):
                raise UserError(f"qat scheme.keep_float: pattern {pat!r} matches no Conv/Linear layer")
        for what in ("weight_bits", "input_bits"):
            for pat in getattr(self.scheme, what):
                if not any(fnmatch.fnmatchcase(p, pat) for p in self.quantized):
                    raise UserError(f"qat scheme.{what}: pattern {pat!r} matches no quantized Conv/Linear layer")
