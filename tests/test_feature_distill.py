"""Feature distillation (``distill.feature_weight``): the student's pooled backbone features pulled towards the
teacher's, the term the fine-tune adds after backbone channel pruning."""

import copy

import numpy as np
import pytest
import torch
from torch.utils.data import TensorDataset

from murso_edge.errors import UserError
from murso_edge.model import MobileURSONet
from murso_edge.train.engine import FitHooks, FitRun, PooledFeatures, Teacher, fit
from murso_edge.train.losses import DistillSettings, distill_loss, feature_loss


def test_feature_loss_by_hand():
    """Per image |s - t|^2 / |t|^2, averaged: (1, 0) against (2, 0) is 1/4, (0, 3) against (0, 3) is 0, a zero
    student is 1; weights as in the other terms (0 leaves an image out of the mean over the batch)."""
    s = torch.tensor([[1.0, 0.0], [0.0, 3.0], [0.0, 0.0]])
    t = torch.tensor([[2.0, 0.0], [0.0, 3.0], [1.0, 1.0]])
    assert feature_loss(s, t).item() == pytest.approx((0.25 + 0.0 + 1.0) / 3)
    assert feature_loss(s, t, weights=torch.tensor([1.0, 0.0, 0.0])).item() == pytest.approx(0.25 / 3)
    with pytest.raises(ValueError, match="feature width"):
        feature_loss(s[:, :1], t)


def _pair():
    torch.manual_seed(0)
    teacher = MobileURSONet(bins=4, position_encoding="uv_logz")
    g = torch.Generator().manual_seed(3)
    x = torch.randn(4, 3, 40, 64, generator=g)
    for m in teacher.modules():  # BatchNorm statistics of these images, so the features are not ~1e-8 of init
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None
    with torch.no_grad():
        teacher.train()(x)
    teacher.eval()
    student = copy.deepcopy(teacher)
    with torch.no_grad():  # a student whose last backbone conv differs from the teacher's
        student.features[-1][0].weight.mul_(0.7)
    q = torch.nn.functional.normalize(torch.randn(4, 4, generator=g), dim=1)
    t = torch.tensor([[0.1, -0.2, 8.0], [0.0, 0.3, 12.0], [-0.4, 0.1, 6.0], [0.2, 0.2, 15.0]])
    return teacher, student, TensorDataset(x, q, t)


def test_engine_adds_the_feature_term_and_removes_its_hooks():
    """lr 0, eval mode: the logged ``distill`` is the output terms plus ``feature_weight`` times the relative
    feature distance, the features computed here in numpy from ``forward_features``; the hooks are gone after."""
    teacher, student, data = _pair()
    settings = DistillSettings(feature_weight=3.0)
    logged: dict[str, float] = {}

    def validate(state, means, lr):
        logged.update(means)
        return {"images_seen": state.images_seen}

    fit(
        student, data, torch.optim.SGD(student.parameters(), lr=0.0), lambda _: 0.0,
        FitRun(head=student.config, total_images=4, batch_size=4), teacher=Teacher(teacher, teacher.config, settings),
        hooks=FitHooks(validate=validate, validate_every=4), train_mode=lambda m: m.eval(),
    )  # fmt: skip
    x = data.tensors[0]
    with torch.no_grad():
        fs, ft = student.forward_features(x).double().numpy(), teacher.forward_features(x).double().numpy()
        outputs = float(distill_loss(settings, student(x), teacher(x), student.config, teacher.config))
    by_hand = float(np.mean(((fs - ft) ** 2).sum(axis=1) / (ft**2).sum(axis=1)))
    assert by_hand > 0.01
    assert logged["distill"] == pytest.approx(outputs + 3.0 * by_hand, rel=1e-5)
    assert not student.features._forward_hooks and not teacher.features._forward_hooks


def test_feature_distillation_alone_moves_the_features_towards_the_teacher():
    """Only the feature term (output terms and labels at 0): twenty AdamW steps on one batch, on the last backbone
    conv (the layer the student's features differ by), shrink the feature distance to the teacher's tenfold."""
    teacher, student, data = _pair()
    settings = DistillSettings(ori_weight=0.0, pos_weight=0.0, label_weight=0.0, feature_weight=1.0)
    x = data.tensors[0]

    def distance() -> float:
        with torch.no_grad():
            return float(feature_loss(student.forward_features(x), teacher.forward_features(x)))

    before = distance()
    repeated = torch.utils.data.ConcatDataset([data] * 20)
    fit(
        student, repeated, torch.optim.AdamW(student.features[-1].parameters(), lr=1e-3), lambda _: 1e-3,
        FitRun(head=student.config, total_images=80, batch_size=4), teacher=Teacher(teacher, teacher.config, settings),
        train_mode=lambda m: m.eval(),
    )  # fmt: skip
    assert distance() < 0.1 * before, (before, distance())


def test_feature_distillation_needs_a_backbone_module():
    """A model without ``features`` (a PT2E QAT graph) is refused by field name, not with an AttributeError."""
    with pytest.raises(UserError, match="distill.feature_weight"):
        PooledFeatures(torch.nn.Linear(2, 2))


def test_feature_distillation_refuses_pruned_features(stage_context):
    """After ``prune_features`` the student has fewer features than its teacher: refused by name before training."""
    from murso_edge.train.finetune import FinetuneSettings, finetune_model

    teacher = MobileURSONet(bins=4, position_encoding="uv_logz")
    student = MobileURSONet(bins=4, position_encoding="uv_logz", num_features=640)
    ctx = stage_context(teacher)
    cfg = FinetuneSettings.model_validate({"images": 8, "batch_size": 4, "distill": {"feature_weight": 1.0}})
    with pytest.raises(UserError, match="640 backbone features and its teacher 1280"):
        finetune_model(cfg, student, ctx, student.config)


@pytest.mark.parametrize("kind", ["qat", "mixed_precision"])
def test_qat_stages_refuse_feature_distillation(kind):
    """QAT trains an exported graph (no ``features`` module): the recipe is refused when it is parsed."""
    from pydantic import ValidationError

    from murso_edge.mixed.stage import MixedPrecisionSettings
    from murso_edge.qat.stage import QatSettings

    cls = {"qat": QatSettings, "mixed_precision": MixedPrecisionSettings}[kind]
    extra = {"param_bytes": 1_000_000} if kind == "mixed_precision" else {}
    with pytest.raises(ValidationError, match="distill.feature_weight"):
        cls.model_validate({"kind": kind, "images": 8, "batch_size": 4, "distill": {"feature_weight": 1.0}, **extra})


def test_a_failed_run_leaves_no_feature_hooks():
    """The hooks come off the student and the teacher even when the run stops with an error (here a validation
    hook that raises after the first step), so a caller that catches it is left with plain models."""
    teacher, student, data = _pair()

    def validate(state, means, lr):
        raise RuntimeError("validation failed")

    with pytest.raises(RuntimeError, match="validation failed"):
        fit(
            student, data, torch.optim.SGD(student.parameters(), lr=0.0), lambda _: 0.0,
            FitRun(head=student.config, total_images=4, batch_size=4),
            teacher=Teacher(teacher, teacher.config, DistillSettings(feature_weight=1.0)),
            hooks=FitHooks(validate=validate, validate_every=4), train_mode=lambda m: m.eval(),
        )  # fmt: skip
    assert not student.features._forward_hooks and not teacher.features._forward_hooks
