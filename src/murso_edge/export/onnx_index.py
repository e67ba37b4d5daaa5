"""One index of an ONNX graph: who produces each tensor, who consumes it, and which tensors are constants.

Every tool that walks a QDQ graph (the budget analysis, the power-of-two rewrite, the artifact check, the QAT
exporter's clean-up) needs the same three maps; building them in one place means one answer to "what feeds this
Conv" and "is this input a constant" everywhere. Torch-free (onnx and numpy only), so the PTQ code and the board
tools can use it.

The index is a snapshot: code that rewires the graph builds a new one afterwards.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import numpy_helper

LAYER_OPS = ("Conv", "Gemm", "MatMul")  # the ops whose inputs a QDQ graph quantizes as activation, weight, bias


class GraphIndex:
    """Producers, consumers and constants of ``graph`` (an ``onnx.GraphProto``) as they are when it is built.

    Example::

        >>> idx = GraphIndex(onnx.load("out/int8/model_int8.onnx").graph)          # doctest: +SKIP
        >>> [n.op_type for n in idx.users(idx.graph.input[0].name)]                 # doctest: +SKIP
        ['QuantizeLinear']
    """

    def __init__(self, graph: onnx.GraphProto) -> None:
        self.graph = graph
        self.initializers: dict[str, onnx.TensorProto] = {i.name: i for i in graph.initializer}
        # a tensor's producer (graph inputs and initializers have none)
        self.producer: dict[str, onnx.NodeProto] = {o: n for n in graph.node for o in n.output}
        # every node reading a tensor, once per input slot that reads it, in graph order
        self.consumers: dict[str, list[onnx.NodeProto]] = {}
        for n in graph.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)
        # Constant nodes holding a tensor (``value``), which exporters use where others use initializers
        self._constant_nodes: dict[str, onnx.TensorProto] = {}
        for n in graph.node:
            if n.op_type == "Constant":
                for a in n.attribute:
                    if a.name == "value":
                        self._constant_nodes[n.output[0]] = a.t
        self._arrays: dict[str, np.ndarray] = {}

    def users(self, name: str) -> list[onnx.NodeProto]:
        """The nodes that read tensor ``name`` (a node reading it twice appears twice)."""
        return self.consumers.get(name, [])

    def is_const(self, name: str) -> bool:
        return name in self.initializers or name in self._constant_nodes

    def const(self, name: str) -> np.ndarray | None:
        """The value of an initializer or a Constant node's tensor (initializers first); None for a computed
        tensor. Arrays are cached: treat them as read-only."""
        if name not in self._arrays:
            t = self.initializers.get(name)
            if t is None:
                t = self._constant_nodes.get(name)
            if t is None:
                return None
            self._arrays[name] = numpy_helper.to_array(t)
        return self._arrays[name]

    def constants(self) -> dict[str, np.ndarray]:
        """Every constant tensor (initializers and Constant nodes) by name."""
        return {name: self.const(name) for name in [*self._constant_nodes, *self.initializers]}  # type: ignore[misc]
