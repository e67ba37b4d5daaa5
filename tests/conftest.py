"""Shared fixtures: tiny models and data so the suite stays fast on 2 cores; how the suite shares the cores.

``make test`` runs the suite under pytest-xdist (``-n auto``: one worker per core, ``--dist loadgroup``). Each
worker then runs torch on its share of the cores (1 thread on a 2-core machine): two workers with two OpenMP threads
each on two cores spin against each other and run slower than one. Tests marked ``slow`` are collected first, so
the long ones start at once on both workers and the many short ones fill in around them. Tests must not depend on
order or share a path: every test writes under its own ``tmp_path`` (or a ``tmp_path_factory`` folder of a fixture).
"""

from __future__ import annotations

import os

import pytest
import torch


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def torch_threads() -> int:
    """Torch threads per test process: the cores divided among the xdist workers, at most 2 (the CI machine)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    return max(1, min(2, _cores() // max(1, workers)))


THREADS = torch_threads()
torch.set_num_threads(THREADS)


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """A command under test may set torch's thread count (a recipe's ``threads``); the next test gets the share back."""
    yield
    if torch.get_num_threads() != THREADS:
        torch.set_num_threads(THREADS)


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config, items):
    """Slow tests first, otherwise in pytest's order (a stable sort keeps its grouping of module fixtures): under
    xdist the longest work starts first (longest-processing-time scheduling), which bounds the wall time by the
    longest test instead of by whatever long test happened to be collected last."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture
def stage_context(tmp_path):
    """``make(baseline, meta=None, eval_data=None)``: a StageContext without calibration data or evaluators, for
    stage functions run directly (the 64x40 tiny model's pre-processing when ``meta`` is None)."""
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing
    from murso_edge.pipeline.base import StageContext

    def make(baseline, meta=None, eval_data=None):
        meta = meta or CheckpointMeta(preprocessing=Preprocessing(input_width=64, input_height=40))
        return StageContext(
            meta=meta,
            seed=0,
            stage_dir=tmp_path,
            baseline=baseline,
            eval_data=eval_data,
            eval_batch_size=8,
            calibration_data=None,
            evaluate_torch=None,
            evaluate_onnx=None,
        )

    return make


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
