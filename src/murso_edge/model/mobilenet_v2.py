"""MobileNet-v2 backbone in plain PyTorch, with torchvision's state_dict key names.

Written here (not imported from torchvision) so that the toolkit has no torchvision dependency, while
checkpoints saved from ``torchvision.models.mobilenet_v2`` (and the Mobile-URSONet authors' code, which wraps it)
load with ``strict=True``: the module tree below reproduces torchvision's attribute names exactly
(``features.<i>.conv.<j>...``, ``features.18.1.running_var``).
"""

from __future__ import annotations

import torch
from torch import nn

# (expansion t, output channels c, repeats n, first stride s), from Sandler et al. 2018, Table 2.
INVERTED_RESIDUAL_SETTING: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)
LAST_CHANNELS = 1280


def _make_divisible(v: float, divisor: int = 8) -> int:
    """Round channel counts the way torchvision does, so width multipliers give its exact shapes."""
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


class ConvBNReLU(nn.Sequential):
    """Conv2d -> BatchNorm2d -> ReLU6 (torchvision's ``Conv2dNormActivation`` layout: keys ``0.*`` and ``1.*``)."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, groups: int = 1) -> None:
        padding = (kernel - 1) // 2
        super().__init__(
            nn.Conv2d(in_ch, out_ch, kernel, stride, padding, groups=groups, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU6(inplace=True),
        )


class InvertedResidual(nn.Module):
    """Expand (1x1) -> depthwise 3x3 -> project (1x1, linear), with a skip when shapes allow."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, expand_ratio: int, hidden: int | None = None) -> None:
        super().__init__()
        # ``hidden``: the expansion width after channel pruning (None: in_ch * expand_ratio, as torchvision)
        hidden = int(round(in_ch * expand_ratio)) if hidden is None else hidden
        self.use_res_connect = stride == 1 and in_ch == out_ch
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers.append(ConvBNReLU(in_ch, hidden, kernel=1))
        layers += [
            ConvBNReLU(hidden, hidden, stride=stride, groups=hidden),
            nn.Conv2d(hidden, out_ch, 1, 1, 0, bias=False),
            nn.BatchNorm2d(out_ch),
        ]
        self.conv = nn.Sequential(*layers)
        self.out_channels = out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.use_res_connect:
            return x + self.conv(x)
        return self.conv(x)


def default_hidden_channels(width_mult: float = 1.0) -> tuple[int, ...]:
    """The expansion width of each of the 17 inverted residual blocks (``features.1`` .. ``features.17``)."""
    widths, in_ch = [], _make_divisible(32 * width_mult)
    for t, c, n, _ in INVERTED_RESIDUAL_SETTING:
        for _ in range(n):
            widths.append(int(round(in_ch * t)))
            in_ch = _make_divisible(c * width_mult)
    return tuple(widths)


def build_features(
    width_mult: float = 1.0, last_channels: int | None = None, hidden_channels: tuple[int, ...] | None = None
) -> tuple[nn.Sequential, int]:
    """Return torchvision's ``features`` Sequential (19 entries) and its output channel count.

    ``last_channels`` overrides the width of the final 1x1 convolution (1280 at width 1.0): a model whose head
    inputs were pruned keeps only that many channels there. ``hidden_channels`` (17 widths, block 1 first)
    overrides the blocks' expansion widths: a model whose backbone was channel-pruned (``prune_channels``).
    """
    default = default_hidden_channels(width_mult)
    hidden = default if hidden_channels is None else tuple(hidden_channels)
    if len(hidden) != len(default) or hidden[0] != default[0] or min(hidden) < 1:
        raise ValueError(
            f"hidden_channels: {len(default)} positive widths expected, the first (block 1, no expansion) "
            f"{default[0]}; got {list(hidden)}"
        )
    in_ch = _make_divisible(32 * width_mult)
    last = last_channels or _make_divisible(LAST_CHANNELS * max(1.0, width_mult))
    layers: list[nn.Module] = [ConvBNReLU(3, in_ch, stride=2)]
    for t, c, n, s in INVERTED_RESIDUAL_SETTING:
        out_ch = _make_divisible(c * width_mult)
        for i in range(n):
            layers.append(InvertedResidual(in_ch, out_ch, s if i == 0 else 1, t, hidden[len(layers) - 1]))
            in_ch = out_ch
    layers.append(ConvBNReLU(in_ch, last, kernel=1))
    features = nn.Sequential(*layers)
    # torchvision's initialisation: kaiming for convs, ones/zeros for BN.
    for m in features.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    return features, last
