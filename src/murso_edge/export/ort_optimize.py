"""Offline onnxruntime graph optimisation for the deploy bundle: one graph, the same kernels on x86 and ARM.

Why: onnxruntime rewrites a QDQ model when it opens it (QDQ pairs fused into ``QLinearConv`` / ``QLinearAdd`` /
``QGemm``, an NHWC layout for the int8 convolutions). On x86 it also rewrites float convolutions into its blocked
``NCHWc`` layout, which ARM builds do not have. The int8 kernels then agree bit for bit across the two ISAs, but
the float stem convolution does not (different summation order), and a one-ulp difference before a
``QuantizeLinear`` flips an int8 code now and then; the flips travel through the network and moved positions by
up to 9 cm between an x86 run and an aarch64 run of the same bundle.

So the bundle carries the graph that onnxruntime builds with every optimisation *except* ``NchwcTransformer``
(measured: node for node and initializer for initializer identical to the graph onnxruntime 1.32 builds on
aarch64), and the board runtime loads it with graph optimisations switched off, so every CPU runs exactly the
hashed graph. One more kernel disagrees: ``QLinearAdd`` (the residual adds) rounds differently on x86 and NEON
for about one value per image (found by dumping every int8 tensor on both ISAs; convolutions, pooling and the head
agreed bit for bit). The saved graph therefore spells each residual add as DequantizeLinear, a float Add and
QuantizeLinear: single IEEE operations that round identically everywhere, at the cost of ten small element-wise
ops. ``portable_session`` runs that same saved graph on the host, so the quantize report's int8 figures are the
ones the board reproduces.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import onnx
import onnxruntime as ort
from onnx import helper

from murso_edge.io import atomic_write

# x86-only layout rewrites: with them the host would run float kernels that no ARM build has.
HOST_ONLY_OPTIMIZERS = ("NchwcTransformer",)


def session_options(threads: int | None) -> ort.SessionOptions:
    """CPU session options shared by every murso-edge onnxruntime session."""
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return opts


def unfuse_qlinear_add(proto: onnx.ModelProto) -> int:
    """Rewrite every ``com.microsoft.QLinearAdd`` as DequantizeLinear x2 -> Add -> QuantizeLinear; returns how many."""
    nodes, count = [], 0
    for n in proto.graph.node:
        if n.op_type != "QLinearAdd" or n.domain != "com.microsoft":
            nodes.append(n)
            continue
        a, a_s, a_z, b, b_s, b_z, c_s, c_z = n.input
        fa, fb, fc = (f"{n.name}/{t}_float" for t in ("a", "b", "sum"))
        nodes += [
            helper.make_node("DequantizeLinear", [a, a_s, a_z], [fa], name=f"{n.name}/dq_a"),
            helper.make_node("DequantizeLinear", [b, b_s, b_z], [fb], name=f"{n.name}/dq_b"),
            helper.make_node("Add", [fa, fb], [fc], name=f"{n.name}/add"),
            helper.make_node("QuantizeLinear", [fc, c_s, c_z], list(n.output), name=f"{n.name}/q"),
        ]
        count += 1
    del proto.graph.node[:]
    proto.graph.node.extend(nodes)
    return count


def optimized_graph(src: Path | str) -> onnx.ModelProto:
    """onnxruntime's fused graph of ``src`` without x86-only rewrites, residual adds un-fused (see module doc)."""
    with tempfile.TemporaryDirectory(prefix="murso-ort-") as d:
        tmp = Path(d) / "optimized.onnx"
        opts = session_options(1)
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.optimized_model_filepath = str(tmp)
        ort.InferenceSession(
            str(src), opts, providers=["CPUExecutionProvider"], disabled_optimizers=list(HOST_ONLY_OPTIMIZERS)
        )
        proto = onnx.load(str(tmp))
    unfuse_qlinear_add(proto)
    return proto


def pre_optimized_session(proto: onnx.ModelProto, threads: int | None = None) -> ort.InferenceSession:
    """Run a saved optimised graph as it is: no further rewrites, so every CPU executes the same kernels."""
    opts = session_options(threads)
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    return ort.InferenceSession(proto.SerializeToString(), opts, providers=["CPUExecutionProvider"])


def portable_session(path: Path | str, threads: int | None = None) -> ort.InferenceSession:
    """A host session that runs exactly the graph a deploy bundle carries (and so what an ARM core computes)."""
    return pre_optimized_session(optimized_graph(path), threads)


def optimize_offline(src: Path | str, dst: Path | str) -> None:
    """Write the bundle's pre-optimised, ISA-neutral graph of ``src`` to ``dst`` (atomically)."""
    proto = optimized_graph(src)
    with atomic_write(dst, "wb") as f:
        f.write(proto.SerializeToString())
