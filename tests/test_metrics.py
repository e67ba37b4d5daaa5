"""ESA score against the hand-computed worked example of esa-score.md."""

import math

import numpy as np
import pytest

from murso_edge.metrics import distance_breakdown, esa_score, g_factor


def test_worked_example():
    q = np.array([[1.0, 0, 0, 0]])
    qh = np.array([[math.cos(math.radians(5)), 0, 0, math.sin(math.radians(5))]])
    t = np.array([[0.0, 0, 10]])
    th = np.array([[0.3, 0, 10.4]])
    r = esa_score(q, t, qh, th)
    assert r["e_q_deg"] == pytest.approx(10.0, abs=1e-9)
    assert r["e_q_rad"] == pytest.approx(0.174533, abs=1e-6)
    assert r["e_t_rel"] == pytest.approx(0.05, abs=1e-12)
    assert r["e_t_m"] == pytest.approx(0.5, abs=1e-12)
    assert r["esa"] == pytest.approx(0.224533, abs=1e-6)
    assert r["n_images"] == 1


def test_mean_over_images_and_sign_invariance():
    q = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    t = np.array([[0.0, 0, 10], [0, 0, 5]])
    r = esa_score(q, t, -q, t)  # q and -q are the same rotation
    assert r["esa"] == pytest.approx(0.0, abs=1e-7)
    r = esa_score(q, t, q, t + np.array([[0, 0, 1.0], [0, 0, 1.0]]))
    assert r["esa"] == pytest.approx((0.1 + 0.2) / 2)


def test_speedplus_floors_zero_tiny_errors():
    q = np.array([[1.0, 0, 0, 0]])
    t = np.array([[0.0, 0, 10]])
    r = esa_score(q, t, q, t + [[0, 0, 0.01]], speedplus_floors=True)  # e_t = 0.001 < 0.002173
    assert r["esa"] == 0.0


def test_distance_breakdown_groups_images():
    q = np.tile([1.0, 0, 0, 0], (3, 1))
    t = np.array([[0, 0, 4.0], [0, 0, 8.0], [0, 0, 9.0]])
    r = esa_score(q, t, q, t * 1.1)
    rows = distance_breakdown(t, r)
    assert [row["n_images"] for row in rows] == [1, 2]
    assert rows[1]["e_t_rel"] == pytest.approx(0.1)


def test_g_factor():
    assert g_factor(0.1555, 0.0571) == pytest.approx(2.7, abs=0.05)


def _benchmark(name: str):
    """A script of benchmarks/ (not a package) loaded as a module, to test its functions by hand."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_flip_split_by_hand():
    """benchmarks/flip_split.py: float scores 1, 1, 1, 1 (sum 4); a model at 1, 1 + pi, 0.7, 1.1: ESA +
    (pi - 0.3 + 0.1) / 4 = +73.5 %; one flip up (pi / 4 = +78.5 %), the rest (-0.3 + 0.1) / 4 = -5 %, mean
    |change| of the rest (0 + 0.3 + 0.1) / 3 = 0.1333."""
    import math

    mod = _benchmark("flip_split")
    r = mod.split(np.ones(4), np.array([1.0, 1.0 + math.pi, 0.7, 1.1]), 0.5)
    assert r["esa_rel_pct"] == pytest.approx(100 * (math.pi - 0.2) / 4)
    assert (r["flips"], r["up"], r["down"]) == (1, 1, 0)
    assert r["flips_pct"] == pytest.approx(100 * math.pi / 4) and r["rest_pct"] == pytest.approx(-5.0)
    assert r["rest_mean_abs"] == pytest.approx(0.4 / 3)


def test_pool_paired_by_hand():
    """benchmarks/pool_paired.py: seed A, 100 images, ESA 0.2 -> 0.3 (paired SE 0.01); seed B, 300 images, 0.4 ->
    0.3 (paired SE 0.02). Pooled: a = (20 + 120) / 400 = 0.35, b = 0.3, difference -0.05, SE sqrt((100 * 0.01)^2 +
    (300 * 0.02)^2) / 400 = sqrt(37) / 400, relative -0.05 / 0.35."""
    import math

    mod = _benchmark("pool_paired")
    rows = [
        {"scene": "v1", "seed": 3, "n_images": 100, "esa_a": 0.2, "esa_b": 0.3, "diff_se": 0.01},
        {"scene": "v1", "seed": 71, "n_images": 300, "esa_a": 0.4, "esa_b": 0.3, "diff_se": 0.02},
    ]
    r = mod.pool(rows)
    assert (r["n_images"], r["seeds"]) == (400, [3, 71])
    assert r["esa_a"] == pytest.approx(0.35) and r["esa_b"] == pytest.approx(0.3)
    assert r["diff"] == pytest.approx(-0.05) and r["diff_se"] == pytest.approx(math.sqrt(37) / 400)
    assert r["rel"] == pytest.approx(-0.05 / 0.35) and "esa_b_se" not in r
