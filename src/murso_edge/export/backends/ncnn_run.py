"""An ncnn bundle run on this host through the ``ncnn`` Python wheel: the x86 reference for ``murso-run``.

It reads only what the board program reads (``ncnn.json``, ``decoding.json``, the param and bin, each checked
against the manifest), sets the ncnn options ``ncnn.json`` names, and decodes as the float model does (softmax over
the bins ``decoding.json`` lists, Markley average, position encoding), so its poses are what the board's should be.
Used by ``benchmarks/ncnn_parity.py`` and the tests; never part of a bundle.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from murso_edge.board.runtime import BundleError, read_verified, verify_bundle
from murso_edge.errors import UserError
from murso_edge.model.orientation import average_quaternions, decode_regression
from murso_edge.model.ursonet import decode_position


def _ncnn() -> Any:
    try:
        import ncnn
    except ImportError:
        raise UserError(
            "running an ncnn bundle on this host needs the ncnn wheel: pip install 'murso-edge[ncnn]'"
        ) from None
    return ncnn


class NcnnPosePredictor:
    """Callable ``x (B,3,H,W) float32 -> (q (B,4), t (B,3))`` over a verified ncnn bundle (one image at a time)."""

    def __init__(self, bundle: Path | str, threads: int = 1) -> None:
        ncnn = _ncnn()
        bundle = Path(bundle)
        try:
            man = verify_bundle(bundle, strict=True)
        except BundleError as err:
            raise UserError(str(err)) from None
        if man.get("backend") != "ncnn":
            raise UserError(f"{bundle}: not an ncnn bundle (backend {man.get('backend', 'onnxruntime')!r})")
        self.config = json.loads(read_verified(bundle, man, man["backend_config"]))
        self.decoding = json.loads(read_verified(bundle, man, "decoding.json"))
        param = read_verified(bundle, man, self.config["param"]).decode()
        weights = read_verified(bundle, man, self.config["bin"])
        self.net = ncnn.Net()
        for k, v in self.config["options"].items():
            setattr(self.net.opt, k, v)
        self.net.opt.num_threads = threads
        # as murso-run's x86 build: ncnn's packed x86 int8 kernels dequantize with an approximate reciprocal
        # (_mm_rcp_ps), its ARM kernels divide; unpacked, x86 divides too, so the host measures the boards' numbers
        self.net.opt.use_packing_layout = False
        if self.net.load_param_mem(param) != 0:
            raise UserError(f"{bundle}: ncnn cannot parse {self.config['param']}")
        self.net.load_model_mem(weights)  # the wheel returns nothing here; a short bin fails at the first extract
        self._keep = (param, weights)  # ncnn's from-memory loader references the buffer it loaded from
        h = self.decoding.get("bin_quaternions")
        self.outer = None
        if h is not None:
            hq = torch.tensor(h, dtype=torch.float64)
            self.outer = (hq[:, :, None] * hq[:, None, :]).reshape(-1, 16)
        self.ncnn = ncnn

    def raw(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The two heads' raw outputs, ``pos`` (B, 3) and ``ori`` (B, K), as the ONNX artifact names them."""
        inp, outs = self.config["input"]["blob"], self.config["outputs"]
        pos, ori = [], []
        for img in np.ascontiguousarray(x, np.float32):
            ex = self.net.create_extractor()
            ex.input(inp, self.ncnn.Mat(img))
            r1, p = ex.extract(outs["position"]["blob"])
            r2, o = ex.extract(outs["orientation"]["blob"])
            if r1 != 0 or r2 != 0:
                raise UserError("ncnn inference failed")
            pos.append(np.array(p, np.float32).reshape(-1))
            ori.append(np.array(o, np.float32).reshape(-1))
        return np.stack(pos), np.stack(ori)

    def extract(self, x: np.ndarray, blob: str) -> np.ndarray:
        """Any intermediate blob of one image (for per-layer comparisons)."""
        ex = self.net.create_extractor()
        ex.input(self.config["input"]["blob"], self.ncnn.Mat(np.ascontiguousarray(x, np.float32)))
        ret, m = ex.extract(blob)
        if ret != 0:
            raise UserError(f"ncnn: cannot extract blob {blob!r}")
        return np.array(m, np.float32)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos, ori = self.raw(x)
        logits = torch.from_numpy(ori)
        if self.outer is None:
            q = decode_regression(logits)
        else:
            q = average_quaternions(torch.softmax(logits.double(), dim=1), self.outer)
        t = decode_position(torch.from_numpy(pos), self.decoding["position_encoding"])
        return q.numpy(), t.numpy()
