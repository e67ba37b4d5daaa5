"""Training: a resumed run gives the same weights as an uninterrupted one; the schedule is a pure function."""

import torch

from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.train.loop import lr_at, train
from murso_edge.train.recipe import TrainRecipe


def _recipe(out, **kw):
    return TrainRecipe.model_validate(
        {
            "out_dir": str(out),
            "seed": 1,
            "threads": 1,
            "model": {"bins": 4, "position_encoding": "uv_logz"},
            "data": {"input_size": [64, 40], "val_images": 4, "workers": 0},
            "optim": {"name": "adamw", "lr": 1e-3, "schedule": "cosine", "warmup_images": 8},
            "batch_size": 4,
            "total_images": 16,
            "val_every_images": 8,
            "checkpoint_every_images": 8,
            **kw,
        }
    )


def test_resume_equals_uninterrupted(tmp_path):
    full = train(_recipe(tmp_path / "a"))
    part = train(_recipe(tmp_path / "b"), max_images=8)
    assert part.name == "last.pt"
    resumed = train(_recipe(tmp_path / "b"), resume=True)
    ma, _ = load_checkpoint(full)
    mb, meta = load_checkpoint(resumed)
    for (k, a), (_, b) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert torch.equal(a, b), k
    assert meta.training["images_seen"] == 16
    log = (tmp_path / "b" / "log.csv").read_text().splitlines()
    assert len(log) == 3 and log[0].startswith("images_seen")  # header + 2 validation rows


def test_lr_schedules():
    r = _recipe("x", total_images=1000, optim={"name": "sgd", "lr": 0.01, "schedule": "step", "milestones": [0.6, 0.9]})
    assert lr_at(r, 0) == 0.01 and abs(lr_at(r, 600) - 0.001) < 1e-12 and abs(lr_at(r, 950) - 1e-4) < 1e-12
    c = _recipe(
        "x",
        total_images=1000,
        optim={"name": "adamw", "lr": 1.0, "schedule": "cosine", "warmup_images": 100, "min_lr_ratio": 0.0},
    )
    assert lr_at(c, 0) < 0.1 and abs(lr_at(c, 100) - 1.0) < 1e-9 and abs(lr_at(c, 550) - 0.5) < 1e-9


def test_resume_from_a_copied_checkpoint(tmp_path):
    """A resumable checkpoint copied elsewhere (e.g. committed) continues in another output folder."""
    full = train(_recipe(tmp_path / "a"))
    part = train(_recipe(tmp_path / "b"), max_images=8)
    resumed = train(_recipe(tmp_path / "c"), resume_from=part)
    ma, _ = load_checkpoint(full)
    mc, _ = load_checkpoint(resumed)
    assert all(torch.equal(a, c) for a, c in zip(ma.state_dict().values(), mc.state_dict().values()))


def test_trains_on_a_speed_folder(tmp_path):
    """source: speed reads a SPEED folder (full-size JPEGs), shrinks frames and trains; validation on its 15 %."""
    from murso_edge.data.geometry import Camera
    from murso_edge.data.speed import write_speed_folder
    from murso_edge.data.synthetic import SyntheticDataset

    ds = SyntheticDataset(4, 14, Camera.speed().resized(320, 200))
    write_speed_folder(tmp_path / "speed", (ds[i] for i in range(14)), "train")
    r = _recipe(
        tmp_path / "run",
        total_images=8,
        data={"source": "speed", "root": str(tmp_path / "speed"), "input_size": [64, 40], "workers": 0},
    )
    out = train(r)
    m, meta = load_checkpoint(out)
    assert meta.training["images_seen"] == 8 and meta.preprocessing.input_width == 64
