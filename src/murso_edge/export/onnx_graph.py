"""Export a (folded) Mobile-URSONet to ONNX, with the checkpoint's metadata carried inside the file.

The graph maps ``image`` (B, 3, H, W) to the raw heads ``pos`` (B, 3) and ``ori`` (B, K); decoding (softmax +
Markley averaging, position encoding) is shared with the float model so that float and int8 are scored alike.
The metadata (bins, position encoding, pre-processing) travels in ``metadata_props['murso_edge']`` so an
artifact is self-describing.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import onnx
import torch

from murso_edge.io import atomic_write
from murso_edge.model.checkpoint import CheckpointMeta

META_KEY = "murso_edge"
INPUT_NAME = "image"
OUTPUT_NAMES = ("pos", "ori")


def export_onnx(
    model: torch.nn.Module, meta: CheckpointMeta, opset: int = 17, keep_batchnorm: bool = False
) -> onnx.ModelProto:
    """Trace ``model`` (eval mode, batch dimension dynamic) to an ONNX ModelProto with metadata attached.

    ``keep_batchnorm`` keeps BatchNormalization nodes (no constant folding), for analysing the unfused network.
    """
    model = model.eval()
    x = torch.zeros(1, 3, meta.preprocessing.input_height, meta.preprocessing.input_width)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # Only the TorchScript exporter's deprecation notice (we pin this exporter on purpose: its graph is what the
        # byte-identity test and the layer attribution rely on); every other warning reaches the user.
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.onnx")
        warnings.filterwarnings("ignore", message=r".*legacy TorchScript-based ONNX export.*")
        torch.onnx.export(
            model,
            (x,),
            buf,
            input_names=[INPUT_NAME],
            output_names=list(OUTPUT_NAMES),
            dynamic_axes={INPUT_NAME: {0: "batch"}, **{o: {0: "batch"} for o in OUTPUT_NAMES}},
            opset_version=opset,
            do_constant_folding=not keep_batchnorm,
            training=torch.onnx.TrainingMode.PRESERVE if keep_batchnorm else torch.onnx.TrainingMode.EVAL,
            dynamo=False,
        )
    proto = onnx.load_from_string(buf.getvalue())
    set_meta(proto, meta)
    onnx.checker.check_model(proto)
    return proto


def set_meta(proto: onnx.ModelProto, meta: CheckpointMeta) -> None:
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta.to_dict(), sort_keys=True)
    proto.producer_name = "murso-edge"


def get_meta(proto: onnx.ModelProto) -> CheckpointMeta | None:
    for p in proto.metadata_props:
        if p.key == META_KEY:
            return CheckpointMeta.from_dict(json.loads(p.value))
    return None


def save_onnx_atomic(proto: onnx.ModelProto, path: Path | str) -> None:
    """Serialise deterministically to a temp file, then rename."""
    with atomic_write(path, "wb") as f:
        f.write(proto.SerializeToString(deterministic=True))


def prune_unused(proto: onnx.ModelProto) -> onnx.ModelProto:
    """Drop nodes whose outputs nobody reads and initializers no node uses (the torch exporter and the quantizer
    leave Clip bounds behind once activations are fused), in place; returns ``proto``."""
    g = proto.graph
    while True:
        used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
        dead = [n for n in g.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            g.node.remove(n)
    used = {i for n in g.node for i in n.input}
    for init in [i for i in g.initializer if i.name not in used]:
        g.initializer.remove(init)
    return proto
