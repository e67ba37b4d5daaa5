"""Shared fixtures: tiny models and data so the suite stays fast on 2 cores."""

from __future__ import annotations

import os

import pytest
import torch

torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """An untrained 4-bin model at 64x40 input, saved in murso-edge's checkpoint format."""
    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing, save_checkpoint

    torch.manual_seed(0)
    m = MobileURSONet(bins=4, position_encoding="uv_logz")
    m.eval()
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    meta = CheckpointMeta(
        preprocessing=Preprocessing(input_width=64, input_height=40),
        training={"recipe": {"data": {"scene": {"distance_max": 20.0}}}},
    )
    save_checkpoint(m, meta, path)
    return path
