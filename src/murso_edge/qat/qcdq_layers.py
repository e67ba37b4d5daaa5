"""The Conv/Linear layers a QAT scheme quantizes, by module path: what the QCDQ export narrows and the packed bytes
count. Its own module (not ``qat.qcdq``) so that the search (``mixed``) can size layers without importing onnx."""

from __future__ import annotations

import fnmatch

import torch


def layer_shapes(model: torch.nn.Module, keep_float: list[str]) -> dict[str, tuple[int, int]]:
    """module path -> (weights, output channels) of every Conv2d/Linear not matched by a ``keep_float`` pattern."""
    out = {}
    for name, m in model.named_modules():
        if not isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)):
            continue
        if not any(fnmatch.fnmatchcase(name, p) for p in keep_float):
            out[name] = (int(m.weight.numel()), int(m.weight.shape[0]))
    return out
