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


@pytest.fixture(scope="session")
def tiny_int8(tmp_path_factory, tiny_checkpoint):
    """The tiny model quantized once: {'recipe': recipe path, 'out': quantize output folder}."""
    import yaml
    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    d = tmp_path_factory.mktemp("tiny_int8")
    cal = d / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "split": "calib", "n": 8}))
    rec = d / "int8.yaml"
    rec.write_text(
        yaml.safe_dump(
            {
                "model": {"path": str(tiny_checkpoint)},
                "eval": {"n": 12},
                "calibration": str(cal),
                "output": str(d / "int8"),
            }
        )
    )
    r = CliRunner().invoke(app, ["quantize", "--recipe", str(rec)])
    assert r.exit_code == 0, r.output
    return {"recipe": rec, "out": d / "int8"}
