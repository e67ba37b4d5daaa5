"""Cross-layer equalisation (Nagel et al. 2019, "Data-Free Quantization") for MobileNet-v2.

Depthwise convolutions are why per-tensor or naive PTQ collapses on MobileNet-v2: after BN folding, channel
ranges of one kernel differ by orders of magnitude. CLE rescales channel ``i`` of a layer by ``1/s_i`` and the
matching input channel of the next layer by ``s_i`` with ``s_i = sqrt(r1_i / r2_i)``, which leaves the function
unchanged when the activation between them is positively homogeneous (ReLU), and equalises ranges.

ReLU6 is not homogeneous (its clip at 6 would have to move to 6/s_i per channel), so, as in the DFQ paper,
equalised pairs get plain ReLU: the float function changes slightly, and the pipeline measures that change.
Only chains with no residual add in between are equalised: expand -> depthwise -> project inside each inverted
residual, and the stem conv -> first block.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from murso_edge.model.mobilenet_v2 import InvertedResidual


def _chains(model: nn.Module) -> list[list[tuple[nn.Conv2d, nn.Module | None]]]:
    """Conv chains (conv, activation module after it or None) along which scales can move."""
    feats = model.features
    chains = []
    stem = feats[0]
    first: InvertedResidual = feats[1]
    chains.append([(stem[0], stem), (first.conv[0][0], first.conv[0]), (first.conv[1], None)])
    for block in list(feats)[2:-1]:
        c = block.conv
        chains.append([(c[0][0], c[0]), (c[1][0], c[1]), (c[2], None)])
    return chains


def _out_range(conv: nn.Conv2d) -> torch.Tensor:
    return conv.weight.detach().abs().flatten(1).amax(dim=1)


def _in_range(conv: nn.Conv2d) -> torch.Tensor:
    w = conv.weight.detach().abs()
    if conv.groups == conv.in_channels and conv.groups > 1:  # depthwise: input channel i == output channel i
        return w.flatten(1).amax(dim=1)
    return w.transpose(0, 1).flatten(1).amax(dim=1)


def _scale_pair(c1: nn.Conv2d, c2: nn.Conv2d) -> float:
    r1, r2 = _out_range(c1), _in_range(c2)
    s = torch.sqrt(r1.clamp_min(1e-12) / r2.clamp_min(1e-12))
    s = torch.where((r1 > 1e-12) & (r2 > 1e-12), s, torch.ones_like(s))
    c1.weight.data /= s.reshape(-1, 1, 1, 1)
    if c1.bias is not None:
        c1.bias.data /= s
    if c2.groups == c2.in_channels and c2.groups > 1:
        c2.weight.data *= s.reshape(-1, 1, 1, 1)
    else:
        c2.weight.data *= s.reshape(1, -1, 1, 1)
    return float((s.log().abs()).max())


def _relu6_to_relu(seq: nn.Module) -> None:
    for name, m in seq.named_children():
        if isinstance(m, nn.ReLU6):
            seq._modules[name] = nn.ReLU(inplace=True)


@torch.no_grad()
def equalize(model: nn.Module, iterations: int = 20, tol: float = 1e-4) -> nn.Module:
    """Return a copy of a BN-folded MobileURSONet with cross-layer-equalised weights (ReLU6 -> ReLU in chains)."""
    model = copy.deepcopy(model).eval()
    for chain in _chains(model):
        for _, act_parent in chain[:-1]:
            _relu6_to_relu(act_parent)
        for _ in range(iterations):
            moved = max(_scale_pair(a[0], b[0]) for a, b in zip(chain, chain[1:]))
            if moved < tol:
                break
    return model


def range_spread(model: nn.Module) -> float:
    """Median over depthwise convs of (largest / smallest output-channel range): what CLE reduces."""
    spreads = []
    for m in model.modules():
        if isinstance(m, nn.Conv2d) and m.groups > 1:
            r = _out_range(m)
            spreads.append(float(r.max() / r.clamp_min(1e-12).min()))
    return float(torch.tensor(spreads).median()) if spreads else 1.0
