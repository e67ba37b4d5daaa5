"""Orientation encoding of Mobile-URSONet: Euler-angle bins, soft targets and Markley averaging.

Follows docs/reference/orientation-encoding.md (URSONet / Mobile-URSONet; the paper's section on soft classification):
- ``N`` bins per Euler dimension, end points included, cartesian product (yaw, pitch, roll) with roll fastest;
- each bin a scalar-first Hamilton quaternion, intrinsic Z-Y-X;
- redundant bins (yaw/roll == max, gimbal-locked pitch) get a zero soft target;
- decoding: ``M = sum_i w_i h_i h_i^T`` then the dominant eigenvector (Markley et al. 2007), batched.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

SMOOTHING_FACTOR = 3.0  # the paper's Delta (S): kernel width, in bins


def euler_zyx_to_quat(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Quaternion [w, x, y, z] of the intrinsic rotation yaw (z), then pitch (y), then roll (x), radians."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return np.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        axis=-1,
    )


@dataclass(frozen=True)
class OrientationBins:
    """The orientation classes of one soft-classification head: the ``n^3`` grid, or the ``kept`` part of it.

    ``kept`` (indices into the full grid, ascending) describes a head whose output rows were pruned: every property
    (Euler angles, quaternions, redundancy, outer products, soft targets) then covers the kept bins only, in the
    order of the head's outputs, so decoding needs no other change.
    """

    n: int
    kept: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.n < 2:
            raise ValueError(f"bins must be >= 2, got {self.n}")
        if self.kept is not None:
            k = np.asarray(self.kept)
            if k.size == 0 or (k < 0).any() or (k >= self.n**3).any() or (np.diff(k) <= 0).any():
                raise ValueError(f"kept bins must be ascending, unique indices in [0, {self.n**3})")

    @cached_property
    def grid_euler_deg(self) -> np.ndarray:
        """(n^3, 3) yaw, pitch, roll of every grid bin in degrees, roll varying fastest."""
        yaw = np.linspace(-180.0, 180.0, self.n)
        pitch = np.linspace(-90.0, 90.0, self.n)
        roll = np.linspace(-180.0, 180.0, self.n)
        grid = np.stack(np.meshgrid(yaw, pitch, roll, indexing="ij"), axis=-1)
        return grid.reshape(-1, 3)

    @cached_property
    def indices(self) -> np.ndarray:
        """Grid index of each head output."""
        return np.arange(self.n**3) if self.kept is None else np.asarray(self.kept, dtype=np.int64)

    @cached_property
    def euler_deg(self) -> np.ndarray:
        """(K, 3) yaw, pitch, roll of each head output's bin in degrees."""
        return self.grid_euler_deg[self.indices]

    @cached_property
    def quaternions(self) -> np.ndarray:
        """(K, 4) unit quaternions h_i of the head's bins."""
        e = np.deg2rad(self.euler_deg)
        return euler_zyx_to_quat(e[:, 0], e[:, 1], e[:, 2])

    @cached_property
    def redundant(self) -> np.ndarray:
        """Boolean mask of bins that repeat another bin (wrapped yaw/roll, gimbal lock)."""
        yaw, pitch, roll = self.euler_deg.T
        return (yaw == 180.0) | (roll == 180.0) | ((np.abs(pitch) == 90.0) & (yaw != -180.0))

    @cached_property
    def redundant_mask_t(self) -> torch.Tensor:
        return torch.from_numpy(self.redundant)

    @property
    def count(self) -> int:
        return int(self.indices.size)

    def outer_products(self) -> torch.Tensor:
        """(K, 16) flattened h_i h_i^T, so decoding a batch is one matmul."""
        h = torch.from_numpy(self.quaternions).double()
        return (h[:, :, None] * h[:, None, :]).reshape(-1, 16)


def soft_targets_torch(
    q: torch.Tensor, h: torch.Tensor, n: int, redundant: torch.Tensor, smoothing: float = SMOOTHING_FACTOR
) -> torch.Tensor:
    """Soft targets for unit quaternions ``q`` (B, 4) over bins ``h`` (K, 4), on whatever device they live."""
    dots = (q @ h.T).abs().clamp(max=1.0)
    theta = 2.0 * torch.arccos(dots)
    sigma2 = (smoothing / n) ** 2 / 12.0
    k = torch.exp(-((theta / torch.pi) ** 2) / (2.0 * sigma2)) * (~redundant.to(q.device)).to(q.dtype)
    # clamp: with pruned bins a label far from every kept bin could underflow to an all-zero row
    return k / k.sum(dim=1, keepdim=True).clamp_min(torch.finfo(k.dtype).tiny)


def average_quaternions(weights: torch.Tensor, outer: torch.Tensor) -> torch.Tensor:
    """Markley's weighted average: dominant eigenvector of ``sum_i w_i h_i h_i^T``, batched.

    ``weights`` is (B, K) and ``outer`` the (K, 16) flattened outer products. Returns (B, 4) unit quaternions with
    a non-negative scalar part (q and -q are the same rotation).
    """
    m = (weights.double() @ outer.double()).reshape(-1, 4, 4)
    _, vecs = torch.linalg.eigh(m)
    q = vecs[:, :, -1]
    sign = torch.where(q[:, :1] < 0, -1.0, 1.0).to(q.dtype)
    return (q * sign).float()


def decode_soft(logits: torch.Tensor, bins: OrientationBins) -> torch.Tensor:
    """Quaternions (B, 4) from soft-classification logits (B, K): softmax then Markley averaging."""
    return average_quaternions(torch.softmax(logits.double(), dim=1), bins.outer_products())


def decode_regression(raw: torch.Tensor) -> torch.Tensor:
    """Quaternions (B, 4) from the 4-output regression head: L2-normalised, scalar part made non-negative."""
    q = raw / raw.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return q * torch.where(q[:, :1] < 0, -1.0, 1.0)
