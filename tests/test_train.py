"""Training: a resumed run gives the same weights as an uninterrupted one; the schedule is a pure function."""

import json

import numpy as np
import pytest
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_resume_from_a_copied_checkpoint(tmp_path):
    """A resumable checkpoint copied elsewhere (e.g. committed) continues in another output folder."""
    full = train(_recipe(tmp_path / "a"))
    part = train(_recipe(tmp_path / "b"), max_images=8)
    resumed = train(_recipe(tmp_path / "c"), resume_from=part)
    ma, _ = load_checkpoint(full)
    mc, _ = load_checkpoint(resumed)
    assert all(torch.equal(a, c) for a, c in zip(ma.state_dict().values(), mc.state_dict().values()))


@pytest.mark.slow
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
    assert meta.training["data"] == "speed input 64x40"
    # trained from the recipe's seeded initialisation: 2 AdamW steps (lr <= 1e-3, no weight decay) move each
    # weight by at most ~lr per step, where another initialisation would differ by the weights' own size (~0.1)
    from murso_edge.train.loop import _make_model

    torch.manual_seed(r.seed)
    init = _make_model(r)
    step = (m.features[0][0].weight - init.features[0][0].weight).abs().max().item()
    assert 0 < step <= 2 * 1e-3 * 1.05
    # validated on the seeded 15 % of the folder (2 of 14 images, none of them in the 12 it trains on): the log's
    # last row is the final weights' ESA on exactly those images
    from murso_edge.data.speed import SpeedDataset, split_train_val
    from murso_edge.evaluate import evaluate_predictor, torch_predictor

    tr, val = split_train_val(SpeedDataset(tmp_path / "speed", "train"), r.seed)
    names = [[s.name for s in (d[i] for i in range(len(d)))] for d in (tr, val)]
    assert (len(names[0]), len(names[1])) == (12, 2) and not set(names[0]) & set(names[1])
    log = json.loads((tmp_path / "run" / "log.json").read_text())
    res, _ = evaluate_predictor(torch_predictor(m), val, meta.preprocessing, batch_size=64)
    assert [row["images_seen"] for row in log] == [8] and log[-1]["val_esa"] == pytest.approx(res["esa"], rel=1e-4)


@pytest.mark.slow
def test_fit_lowers_the_loss_on_a_fixed_batch():
    """``fit`` optimises: ten AdamW steps on one repeated batch of four images lower that batch's loss (BatchNorm
    frozen and no dropout, so the eval-mode loss before and after is exactly the objective being stepped on)."""
    from murso_edge.data.geometry import Camera
    from murso_edge.data.preprocess import to_input
    from murso_edge.data.synthetic import SyntheticDataset
    from murso_edge.model import MobileURSONet
    from murso_edge.model.checkpoint import Preprocessing
    from murso_edge.train.engine import FitRun, FreezeBatchNorm, fit, make_optimizer
    from murso_edge.train.losses import orientation_loss_bins, position_loss

    torch.manual_seed(0)
    model = MobileURSONet(bins=4, dropout=0.0, position_encoding="uv_logz")
    ds, pre = SyntheticDataset(9, 4, Camera.speed().resized(64, 40)), Preprocessing(input_width=64, input_height=40)
    batch = [
        (torch.from_numpy(to_input(s.image, pre)), torch.from_numpy(s.q).float(), torch.from_numpy(s.t).float())
        for s in (ds[i] for i in range(4))
    ]
    x, q, t = (torch.stack(v) for v in zip(*batch))
    bins = model.config.orientation_bins()
    h = torch.from_numpy(bins.quaternions).float()

    def loss() -> float:
        model.eval()
        with torch.no_grad():
            pos, ori = model(x)
            return float(orientation_loss_bins(ori, q, t, bins, h) + position_loss(pos, t, "uv_logz"))

    class Repeat(torch.utils.data.Dataset):
        def __len__(self):
            return 40

        def __getitem__(self, i):
            return batch[i % 4]

    before = loss()
    opt = make_optimizer(model, "adamw", 1e-3)
    run = FitRun(head=model.config, total_images=40, batch_size=4)
    state = fit(model, Repeat(), opt, lambda _: 1e-3, run, callbacks=[FreezeBatchNorm(0)])
    after = loss()
    assert state.images_seen == 40 and after < 0.8 * before, (before, after)


@pytest.mark.slow
def test_finetune_a_released_model_and_resume_bit_for_bit(tmp_path, tiny_checkpoint):
    """init.from_model + orientation_head copy fine-tunes a released model; stopping and resuming gives the same
    weights as an uninterrupted run, and the start really is the released model (its weights moved, not reset)."""
    init = {"from_model": str(tiny_checkpoint), "orientation_head": "copy"}
    full = train(_recipe(tmp_path / "a", init=init))
    train(_recipe(tmp_path / "b", init=init), max_images=8)
    resumed = train(_recipe(tmp_path / "b", init=init), resume=True)
    ma, _ = load_checkpoint(full)
    mb, _ = load_checkpoint(resumed)
    assert all(torch.equal(a, b) for a, b in zip(ma.state_dict().values(), mb.state_dict().values()))
    src, _ = load_checkpoint(tiny_checkpoint)
    # BatchNorm running means move a little from the released values; a fresh init would have zeros there
    d = (ma.features[1].conv[0][1].running_mean - src.features[1].conv[0][1].running_mean).abs().max()
    assert 0 < d < 1.0


def test_warm_start_nearest_bins_keeps_the_decoded_orientation():
    """An 8-bin distribution spread over 16 bins by nearest-bin row copy decodes within a few degrees of the 8-bin
    decoding (peaked distributions around random rotations), and never onto a redundant source bin."""
    from murso_edge.model.orientation import OrientationBins, decode_soft
    from murso_edge.train.warm_start import nearest_bin_rows

    a, b = OrientationBins(8), OrientationBins(16)
    rows = nearest_bin_rows(a, b)
    assert rows.shape == (4096,) and not a.redundant[rows].any()
    g = torch.Generator().manual_seed(0)
    q = torch.randn(64, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    logits8 = 20 * (q @ torch.from_numpy(a.quaternions).T) ** 2
    q8, q16 = decode_soft(logits8, a), decode_soft(logits8[:, torch.from_numpy(rows)], b)
    ang = 2 * np.degrees(np.arccos(np.clip((q8 * q16).sum(1).abs().numpy(), 0, 1)))
    assert ang.max() < 10.0  # the 8-bin grid spacing is 51.4 deg


@pytest.mark.slow
def test_torchrun_two_processes_gloo_end_with_identical_weights(tmp_path):
    """`torchrun --nproc_per_node 2` (gloo on CPU): each rank renders its own shard of every global batch, DDP
    averages the gradients, and both ranks' weights (checksums gathered from each rank) end identical."""
    import socket
    import subprocess
    import sys

    import yaml

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rec = tmp_path / "r.yaml"
    r = _recipe(tmp_path / "run", total_images=32, val_every_images=16, checkpoint_every_images=16, channels_last=False)
    rec.write_text(yaml.safe_dump(r.model_dump(mode="json")))
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(port),
        "-m",
        "murso_edge.cli.main",
        "train",
        "--recipe",
        str(rec),
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    _, meta = load_checkpoint(tmp_path / "run" / "model.pt")
    d = meta.training["distributed"]
    assert d["world_size"] == 2 and d["backend"] == "gloo"
    assert len(d["rank_weight_sha256"]) == 2 and d["rank_weight_sha256"][0] == d["rank_weight_sha256"][1]
    assert meta.training["images_seen"] == 32  # 4 steps of 2 ranks x 4 images
    from murso_edge.distributed import rank_shard

    shards = [rank_shard(0, 4, 4, r, 2) for r in (0, 1)]
    assert sorted(shards[0] + shards[1]) == list(range(32)) and not set(shards[0]) & set(shards[1])


@pytest.mark.slow
def test_finetune_keep_best_returns_the_best_state_on_validation(tiny_checkpoint, stage_context):
    """With keep_best, the stage's model is the state with the lowest validation ESA among those it scored (the
    starting model included); its validation ESA, measured again here, is that minimum."""
    from murso_edge.data.sources import open_dataset
    from murso_edge.evaluate import evaluate_predictor, torch_predictor
    from murso_edge.train.finetune import FinetuneSettings, run_finetune

    model, meta = load_checkpoint(tiny_checkpoint)
    ev = open_dataset("synthetic", "test", meta, 8)
    ctx = stage_context(model, meta, ev)
    cfg = FinetuneSettings.model_validate(
        {"images": 24, "batch_size": 4, "optim": {"lr": 3e-3}, "keep_best": {"every_images": 8, "val_images": 16}}
    )
    out = run_finetune(cfg, model, ctx)
    kb = out.details["keep_best"]
    scores = dict(kb["val_esa"])
    assert set(scores) == {0, 8, 16, 24} and scores[kb["kept_images"]] == min(scores.values())
    val = open_dataset("synthetic", "val", meta, 16)
    again = evaluate_predictor(torch_predictor(out.model), val, meta.preprocessing, 8)[0]["esa"]
    assert again == pytest.approx(scores[kb["kept_images"]], rel=1e-6)
    assert out.model is not model


def test_weight_average_by_hand():
    """EMA and uniform averages of a known weight sequence, computed by hand: ema(0.5) of 0, 2, 4 -> 2.5 after
    0 -> 1 -> 2.5; uniform mean of 0, 2, 4 = 2. Steps before ``start_images`` take no part."""
    from murso_edge.train.average import ParamAverager, WeightAverage

    for cfg, expect in [(WeightAverage(method="ema", decay=0.5, start_images=8), 2.5),
                        (WeightAverage(method="uniform", start_images=8), 2.0)]:  # fmt: skip
        lin = torch.nn.Linear(1, 1, bias=False)
        avg = ParamAverager(cfg)
        for seen, w in [(0, 100.0), (4, -50.0), (8, 0.0), (12, 2.0)]:
            lin.weight.data.fill_(w)
            avg.on_step(lin, seen)
        lin.weight.data.fill_(4.0)  # the last step's result
        rec = avg.finish(lin)
        assert lin.weight.item() == pytest.approx(expect)
        assert rec["averaged_states"] == 3 and rec["from_images"] == 8


@pytest.mark.slow
def test_finetune_average_is_the_ema_of_the_trajectory(tiny_checkpoint, stage_context):
    """The stage's averaged weights equal an EMA computed here from the weights a plain run passes through."""
    import copy

    from murso_edge.train.finetune import FinetuneSettings, finetune_model

    model, meta = load_checkpoint(tiny_checkpoint)
    ctx = stage_context(model, meta)
    base = {"images": 24, "batch_size": 4, "optim": {"lr": 3e-3}, "threads": 1}
    trail: list[tuple[int, torch.Tensor]] = []

    class Record:
        def on_step(self, m, seen):
            trail.append((seen, m.pos[0].weight.detach().clone()))

    plain = copy.deepcopy(model)
    finetune_model(FinetuneSettings.model_validate(base), plain, ctx, plain.config, callbacks=[Record()])
    trail.append((24, plain.pos[0].weight.detach().clone()))
    expect = None
    for seen, w in trail:
        if seen >= 12:
            expect = w.clone() if expect is None else 0.8 * expect + 0.2 * w
    averaged = copy.deepcopy(model)
    cfg = FinetuneSettings.model_validate({**base, "average": {"decay": 0.8, "start_images": 12}})
    state = finetune_model(cfg, averaged, ctx, averaged.config)
    assert state.average == {"method": "ema", "from_images": 12, "averaged_states": 4, "decay": 0.8}
    assert torch.allclose(averaged.pos[0].weight, expect, atol=1e-7)
    assert not torch.allclose(averaged.pos[0].weight, plain.pos[0].weight, atol=1e-6)


def test_average_settings_refuse_ambiguous_or_empty_averaging():
    from pydantic import ValidationError

    from murso_edge.qat.stage import QatSettings
    from murso_edge.train.finetune import FinetuneSettings

    with pytest.raises(ValidationError, match="keep_best"):
        FinetuneSettings(images=100, average={"start_images": 50}, keep_best={})
    with pytest.raises(ValidationError, match="not before the run's end"):
        FinetuneSettings(images=100, average={"start_images": 100})
    with pytest.raises(ValidationError, match="before the observers freeze"):
        QatSettings(images=100, freeze_observers_after_images=60, average={"start_images": 40})
    with pytest.raises(ValidationError, match="needs freeze_observers_after_images"):
        QatSettings(images=100, average={"start_images": 40})
    assert QatSettings(images=100, freeze_observers_after_images=60, average={"start_images": 60}).average


def test_mode_margin_loss_by_hand():
    """Bins at four orthogonal quaternions, teacher masses 0.55 / 0.45 on the first two (M_t = diag(.55, .45, 0,
    0): g_t = 0.1). A student that swaps them (g_s = -0.1) costs (0.5 * 0.1 + 0.1) / 0.1 = 1.5; one that keeps
    them costs 0; one at 0.52 / 0.48 (g_s = 0.04 < 0.05) costs 0.01 / 0.1 = 0.1. Two such images average."""
    from murso_edge.train.losses import mode_margin_loss

    h = torch.eye(4)

    def logits(*p):
        return torch.log(torch.tensor([list(p) + [1e-12] * (4 - len(p))]))

    t = logits(0.55, 0.45)
    assert mode_margin_loss(logits(0.45, 0.55), t, h).item() == pytest.approx(1.5, abs=1e-5)
    assert mode_margin_loss(t, t, h).item() == pytest.approx(0.0, abs=1e-6)
    assert mode_margin_loss(logits(0.52, 0.48), t, h).item() == pytest.approx(0.1, abs=1e-5)
    both = mode_margin_loss(torch.cat([logits(0.45, 0.55), t]), torch.cat([t, t]), h)
    assert both.item() == pytest.approx(0.75, abs=1e-5)
    # clearly unimodal teacher (g_t = 0.8): a student at 0.6 / 0.4 (g_s = 0.2 < 0.4) costs 0.2 / 0.8
    assert mode_margin_loss(logits(0.6, 0.4), logits(0.9, 0.1), h).item() == pytest.approx(0.25, abs=1e-5)


def test_margin_term_on_a_regression_head_is_a_user_error(stage_context):
    """The mode-margin term needs orientation bins; on a regression head it is refused by name, before training."""
    from murso_edge.errors import UserError
    from murso_edge.model import MobileURSONet
    from murso_edge.train.finetune import FinetuneSettings, finetune_model

    model = MobileURSONet(bins=None, position_encoding="uv_logz")
    ctx = stage_context(model)
    cfg = FinetuneSettings.model_validate({"images": 8, "batch_size": 4, "distill": {"margin_weight": 1.0}})
    with pytest.raises(UserError, match="distill.margin_weight"):
        finetune_model(cfg, model, ctx, model.config)


def test_training_and_the_qat_exponent_search_score_one_distillation_loss():
    """Both places that score distillation take the settings object: on the same batch, with the mode-margin term
    on, the term the engine adds to its training loss (logged as ``distill`` after one step at lr 0, eval mode so
    dropout is off) and the exponent search's score are one number. The search used to pass temperature, weights
    and pos_loss only, dropping margin_weight / margin_keep: its score was the same loss without the margin term,
    lower by ``margin_weight * mode_margin_loss`` (computed here on its own)."""
    import copy

    from torch.utils.data import TensorDataset

    from murso_edge.model import MobileURSONet
    from murso_edge.qat.stage import search_loss
    from murso_edge.train.engine import FitHooks, FitRun, Teacher, fit
    from murso_edge.train.losses import DistillSettings, distill_loss, mode_margin_loss

    torch.manual_seed(0)
    teacher = MobileURSONet(bins=4, position_encoding="uv_logz").eval()
    with torch.no_grad():  # an untrained head is near uniform: give the teacher clear orientation modes
        teacher.ori[1].bias.copy_(3.0 * torch.randn(teacher.ori[1].bias.shape))
    student = copy.deepcopy(teacher)
    with torch.no_grad():  # a student that ranks the teacher's modes the other way round
        student.ori[1].bias.neg_()
        student.pos[0].bias.add_(0.1)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(4, 3, 40, 64, generator=g)
    q = torch.nn.functional.normalize(torch.randn(4, 4, generator=g), dim=1)
    t = torch.tensor([[0.1, -0.2, 8.0], [0.0, 0.3, 12.0], [-0.4, 0.1, 6.0], [0.2, 0.2, 15.0]])
    settings = DistillSettings(pos_weight=10.0, margin_weight=2.0, margin_keep=0.9)

    logged: dict[str, float] = {}

    def validate(state, means, lr):
        logged.update(means)
        return {"images_seen": state.images_seen}

    before = [p.detach().clone() for p in student.parameters()]
    fit(
        student, TensorDataset(x, q, t), torch.optim.SGD(student.parameters(), lr=0.0), lambda _: 0.0,
        FitRun(head=student.config, total_images=4, batch_size=4), teacher=Teacher(teacher, teacher.config, settings),
        hooks=FitHooks(validate=validate, validate_every=4), train_mode=lambda m: m.eval(),
    )  # fmt: skip
    assert all(torch.equal(a, b) for a, b in zip(before, student.parameters()))  # lr 0: the batch was scored as is
    with torch.no_grad():
        searched = search_loss(settings, student, teacher, [x.numpy()])(student(x), 0)
    assert searched == pytest.approx(logged["distill"], rel=1e-6)

    with torch.no_grad():
        s_ori, t_ori = student(x)[1], teacher(x)[1]
        h = torch.from_numpy(student.config.orientation_bins().quaternions).float()
        margin = settings.margin_weight * float(mode_margin_loss(s_ori, t_ori, h, settings.margin_keep))
        old = float(distill_loss(settings.model_copy(update={"margin_weight": 0.0}), student(x), teacher(x),
                                 student.config, teacher.config))  # fmt: skip
    assert margin > 0.05 * searched  # the term the old search left out is not negligible on this batch
    assert searched == pytest.approx(old + margin, rel=1e-6)
    print(f"distill: engine {logged['distill']:.6f} search {searched:.6f} old search {old:.6f} margin {margin:.6f}")


def test_a_total_that_is_not_a_whole_number_of_batches_ends_with_model_pt(tmp_path):
    """18 images at batch 4 is 4 whole steps (16 images): the run ends there, validates and writes model.pt
    (it used to stop at 16 with only last.pt, never reaching 18)."""
    out = train(_recipe(tmp_path / "a", total_images=18, val_every_images=100))
    assert out.name == "model.pt" and out.is_file()
    _, meta = load_checkpoint(out)
    assert meta.training["images_seen"] == 16
    log = (tmp_path / "a" / "log.csv").read_text().splitlines()
    assert len(log) == 2 and log[1].startswith("16,")  # header + the final validation row
