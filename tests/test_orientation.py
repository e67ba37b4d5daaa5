"""Orientation encoding against independent references (orientation-encoding.md, hand-built quaternions)."""

import math

import numpy as np
import pytest
import torch

from murso_edge.model.orientation import (
    OrientationBins,
    average_quaternions,
    decode_soft,
    euler_zyx_to_quat,
    soft_targets_torch,
)


def _targets(bins: OrientationBins, q: np.ndarray) -> torch.Tensor:
    """The training loss's soft targets (train/losses.py: float32 labels and bin quaternions) for unit ``q``."""
    h = torch.from_numpy(bins.quaternions).float()
    return soft_targets_torch(torch.from_numpy(np.asarray(q, np.float32)), h, bins.n, bins.redundant_mask_t)


@pytest.mark.parametrize(("n", "expected"), [(8, 204), (12, 496), (16, 916)])
def test_redundant_bins_count_matches_reference(n, expected):
    assert int(OrientationBins(n).redundant.sum()) == expected


def test_bin_order_roll_fastest():
    e = OrientationBins(8).euler_deg
    assert list(e[0]) == [-180, -90, -180]
    assert e[1][2] > e[0][2] and e[1][0] == e[0][0]


def test_euler_matches_hand_quaternion():
    # pure yaw of 90 deg about z: [cos 45, 0, 0, sin 45]
    q = euler_zyx_to_quat(np.array(math.pi / 2), np.array(0.0), np.array(0.0))
    assert np.allclose(q, [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    # pure roll of 90 deg about x
    q = euler_zyx_to_quat(np.array(0.0), np.array(0.0), np.array(math.pi / 2))
    assert np.allclose(q, [math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0])


def test_soft_target_peaks_at_nearest_bin():
    bins = OrientationBins(8)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        target = _targets(bins, q[None])[0].numpy()
        angles = 2 * np.arccos(np.clip(np.abs(bins.quaternions @ q), 0, 1))
        angles[bins.redundant] = np.inf
        assert np.argmax(target) == np.argmin(angles)
        assert target.sum() == pytest.approx(1.0, abs=1e-5)
        assert target[bins.redundant].max() == 0.0


def test_decoding_one_hot_returns_bin_quaternion():
    bins = OrientationBins(8)
    for i in (0, 77, 300, 511):
        if bins.redundant[i]:
            continue
        logits = torch.full((1, 512), -1e4)
        logits[0, i] = 0.0
        q = decode_soft(logits, bins)[0].numpy()
        assert abs(abs(q @ bins.quaternions[i]) - 1.0) < 1e-6


def _axis_angle(axis, deg):
    a = np.deg2rad(deg) / 2
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.array([np.cos(a), *(np.sin(a) * axis)])


def test_average_of_two_quaternions_20deg_apart_is_10deg_midpoint():
    h = np.stack([_axis_angle([0, 0, 1], 0), _axis_angle([0, 0, 1], 20)])
    outer = torch.from_numpy((h[:, :, None] * h[:, None, :]).reshape(2, 16))
    q = average_quaternions(torch.tensor([[0.5, 0.5]]), outer)[0].numpy()
    assert np.allclose(q, _axis_angle([0, 0, 1], 10), atol=1e-6)


def test_sign_flips_change_nothing():
    bins = OrientationBins(8)
    q = _axis_angle([1, 2, 3], 70)
    assert torch.allclose(_targets(bins, q[None]), _targets(bins, -q[None]))
    h = np.stack([_axis_angle([0, 1, 0], 30), _axis_angle([0, 1, 0], 50)])
    flipped = h * np.array([[1.0], [-1.0]])
    outer = lambda a: torch.from_numpy((a[:, :, None] * a[:, None, :]).reshape(2, 16))  # noqa: E731
    w = torch.tensor([[0.3, 0.7]])
    assert torch.allclose(average_quaternions(w, outer(h)), average_quaternions(w, outer(flipped)), atol=1e-6)
