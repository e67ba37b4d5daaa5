"""The standard error a report gives beside each ESA degradation: a hand-computed case, and a simulation of what it
claims to estimate (the spread of the degradation between independent image sets of the same kind)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from murso_edge.pipeline.report import degradation, paired_se_rel


def test_paired_se_by_hand():
    base = np.array([1.0, 1.0, 1.0, 1.0])
    s = np.array([1.0, 2.0, 3.0, 4.0])  # differences 0 1 2 3: sample std sqrt(5/3), over sqrt(4), over mean 1
    assert paired_se_rel(s, base) == pytest.approx(math.sqrt(5 / 3) / 2)
    # what both models get wrong alike cancels: a constant shift has no spread
    assert paired_se_rel(base * 3 + 0.5, base * 3) == pytest.approx(0.0)


def test_paired_se_refuses_what_it_cannot_estimate():
    assert paired_se_rel(np.array([1.0]), np.array([1.0])) is None
    assert paired_se_rel(np.array([1.0, 2.0]), np.array([1.0, 2.0, 3.0])) is None
    assert paired_se_rel(np.array([1.0, 2.0]), np.array([0.0, 0.0])) is None
    m = {"esa": 0.3, "e_q_deg": 10.0, "e_t_rel": 0.03}
    assert "esa_rel_se" not in degradation(m, m)  # no per-image scores: no SE, the other keys as before
    assert set(degradation(m, m, np.ones(3), np.ones(3))) == {"esa_rel", "esa_abs", "e_q_deg_abs", "e_t_rel_abs",
                                                            "esa_rel_se"}  # fmt: skip


def test_paired_se_matches_the_spread_between_image_sets():
    """A model that flips 1 % of images (their score up by 0.8 or down by 0.2) and jitters the rest: the SE
    computed from one set of 2000 images agrees with the standard deviation of the degradation over 400
    independent sets."""
    rng = np.random.default_rng(0)
    degs, ses = [], []
    for _ in range(400):
        base = rng.gamma(2.0, 0.12, 2000)
        flip = rng.random(2000) < 0.01
        s = base + rng.normal(0.002, 0.02, 2000) + np.where(flip, rng.choice([-1.0, 1.0], 2000) * 0.5 + 0.3, 0.0)
        s = np.maximum(s, 0.0)
        degs.append(s.mean() / base.mean() - 1)
        ses.append(paired_se_rel(s, base))
    assert np.median(ses) == pytest.approx(np.std(degs, ddof=1), rel=0.15)
