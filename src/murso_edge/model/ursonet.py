"""Mobile-URSONet: MobileNet-v2 features -> global average pool -> position and orientation Linear branches.

Attribute names follow the authors' code (``features``, ``pos``, ``ori``) so that their
``torch.save(model.state_dict())`` checkpoints load with ``strict=True``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from murso_edge.model.mobilenet_v2 import build_features
from murso_edge.model.orientation import OrientationBins, decode_regression, decode_soft

PositionEncoding = Literal["xyz", "uv_logz"]


@dataclass(frozen=True)
class ModelConfig:
    """What fixes a Mobile-URSONet's shapes and how its outputs are read.

    ``bins=None`` is the quaternion-regression variant. ``position_encoding`` says what the position head
    predicts: ``xyz`` (the authors' raw t, metres) or ``uv_logz`` (x/z, y/z, log z), rebuilt to t by
    :func:`decode_position`.
    """

    bins: int | None = 8
    width_mult: float = 1.0
    dropout: float = 0.2
    position_encoding: PositionEncoding = "xyz"
    # The head as it is after pruning (None: unpruned). ``num_features``: channels of the backbone's last 1x1 conv,
    # i.e. the heads' input width (1280 at width 1.0). ``kept_bins``: the orientation outputs' indices into the
    # bins^3 grid. ``ori_rank``: a low-rank orientation head Linear(F, r, no bias) -> Linear(r, K).
    num_features: int | None = None
    kept_bins: tuple[int, ...] | None = None
    ori_rank: int | None = None
    # ``hidden_channels``: the 17 inverted residual blocks' expansion widths after backbone channel pruning
    # (``prune_channels``; None: MobileNet-v2's own, 32, 96, 144, ... 960).
    hidden_channels: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.kept_bins is not None:
            object.__setattr__(self, "kept_bins", tuple(int(i) for i in self.kept_bins))
        if self.hidden_channels is not None:
            object.__setattr__(self, "hidden_channels", tuple(int(i) for i in self.hidden_channels))

    @property
    def ori_outputs(self) -> int:
        if self.bins is None:
            return 4
        return self.bins**3 if self.kept_bins is None else len(self.kept_bins)

    def orientation_bins(self) -> OrientationBins | None:
        """The head's bins (kept ones only), or None for the regression variant."""
        return None if self.bins is None else OrientationBins(self.bins, self.kept_bins)

    @property
    def pruned(self) -> bool:
        return (
            self.num_features is not None
            or self.kept_bins is not None
            or self.ori_rank is not None
            or self.hidden_channels is not None
        )


# The paper's variants (Table "Effect of the number of bins"), as data.
VARIANTS: dict[str, ModelConfig] = {
    "regression": ModelConfig(bins=None),
    **{f"bins{n}": ModelConfig(bins=n) for n in (8, 12, 16, 24, 32)},
}


class MobileURSONet(nn.Module):
    """Spacecraft pose network: image (B, 3, H, W) -> (position head output (B, 3), orientation logits (B, K)).

    Example::

        >>> m = MobileURSONet(bins=8)
        >>> pos, ori = m(torch.zeros(1, 3, 120, 192))
        >>> tuple(ori.shape)
        (1, 512)
    """

    def __init__(
        self,
        bins: int | None = 8,
        width_mult: float = 1.0,
        dropout: float = 0.2,
        position_encoding: PositionEncoding = "xyz",
        *,
        num_features: int | None = None,
        kept_bins: tuple[int, ...] | None = None,
        ori_rank: int | None = None,
        hidden_channels: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__()
        self.config = ModelConfig(
            bins, width_mult, dropout, position_encoding, num_features, kept_bins, ori_rank, hidden_channels
        )
        if kept_bins is not None and bins is None:
            raise ValueError("kept_bins needs a soft-classification model (bins)")
        self.features, n_feat = build_features(width_mult, num_features, self.config.hidden_channels)
        self.num_features = n_feat
        self.pos = nn.Sequential(nn.Linear(n_feat, 3))
        k = self.config.ori_outputs
        if ori_rank is None:
            self.ori = nn.Sequential(nn.Dropout(dropout), nn.Linear(n_feat, k))
        else:
            self.ori = nn.Sequential(
                nn.Dropout(dropout), nn.Linear(n_feat, ori_rank, bias=False), nn.Linear(ori_rank, k)
            )
        self.bins = self.config.orientation_bins()

    @classmethod
    def from_config(cls, cfg: ModelConfig) -> MobileURSONet:
        return cls(
            cfg.bins,
            cfg.width_mult,
            cfg.dropout,
            cfg.position_encoding,
            num_features=cfg.num_features,
            kept_bins=cfg.kept_bins,
            ori_rank=cfg.ori_rank,
            hidden_channels=cfg.hidden_channels,
        )

    def set_config(self, cfg: ModelConfig) -> None:
        """Record a new head description after an in-place structural change (pruning), keeping ``bins`` in step."""
        self.config = cfg
        self.bins = cfg.orientation_bins()
        self.num_features = self.pos[0].in_features

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """Backbone and global average pool: (B, 1280) features, the input of both branches."""
        return torch.flatten(nn.functional.adaptive_avg_pool2d(self.features(x), 1), 1)

    def forward_head(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.pos(f), self.ori(f)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_head(self.forward_features(x))

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoded pose: quaternions (B, 4) and positions in metres (B, 3)."""
        pos, ori = self(x)
        return decode_orientation(ori, self.bins), decode_position(pos, self.config.position_encoding)


def decode_orientation(ori: torch.Tensor, bins: OrientationBins | None) -> torch.Tensor:
    """Quaternions from the orientation head's raw output, for either variant."""
    return decode_regression(ori) if bins is None else decode_soft(ori, bins)


def decode_position(pos: torch.Tensor, encoding: PositionEncoding) -> torch.Tensor:
    """Metric position t (B, 3) from the position head's output."""
    if encoding == "xyz":
        return pos
    if encoding == "uv_logz":
        z = torch.exp(pos[:, 2:3].clamp(-5.0, 6.0))
        return torch.cat([pos[:, :2] * z, z], dim=1)
    raise ValueError(f"unknown position_encoding {encoding!r}")


def encode_position(t: torch.Tensor, encoding: PositionEncoding) -> torch.Tensor:
    """Inverse of :func:`decode_position` (the regression target of the position head)."""
    if encoding == "xyz":
        return t
    z = t[:, 2:3]
    return torch.cat([t[:, :2] / z, torch.log(z)], dim=1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
