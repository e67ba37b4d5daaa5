"""A shift set may not render the poses of the recipe's calibration images, whichever seed the calibration file
names (issue 25: the held-out check knew only the calib split's seed 2, so a calibration file with ``seed: 7`` or
``split: val`` let a shift set on that seed through: another look at the very poses the ranges were fitted on)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from murso_edge.errors import UserError
from murso_edge.pipeline.recipe import load_recipe
from murso_edge.pipeline.shift import resolve_shift_sets


def _resolve(d: Path, calibration: dict, seed: int):
    cal = d / "cal.yaml"
    cal.write_text(yaml.safe_dump(calibration))
    rec = {
        "format_version": 2,
        "stages": [{"kind": "fold_bn"}],
        "calibration": str(cal),
        "eval": {"n": 8, "shift": [{"name": "a", "scene": "shift-dark", "seed": seed}]},
    }
    p = d / "r.yaml"
    p.write_text(yaml.safe_dump(rec))
    return resolve_shift_sets(load_recipe(p), p)


def test_shift_seed_of_a_calibration_file_with_its_own_seed_is_refused(tmp_path):
    with pytest.raises(UserError, match=r"r.yaml: field 'eval.shift.0.seed': seed 7 renders the poses of the calibra"):
        _resolve(tmp_path, {"kind": "synthetic", "n": 4, "seed": 7}, 7)


def test_shift_seed_of_a_calibration_file_on_another_split_is_refused(tmp_path):
    with pytest.raises(UserError, match=r"seed 1 renders the poses of the calibration images \(.*cal.yaml\)"):
        _resolve(tmp_path, {"kind": "synthetic", "n": 4, "split": "val"}, 1)


def test_other_seeds_and_speed_lists_pass(tmp_path):
    assert [s.seed for s in _resolve(tmp_path, {"kind": "synthetic", "n": 4, "seed": 7}, 8)] == [8]
    speed_list = {"kind": "speed_list", "root": str(tmp_path), "files": ["a.jpg"]}
    assert [s.seed for s in _resolve(tmp_path, speed_list, 7)] == [7]
    # the shipped calibration file renders the calib split (seed 2), refused as before
    with pytest.raises(UserError, match=r"seed 2 renders the poses of calibration"):
        _resolve(tmp_path, {"kind": "synthetic", "n": 4}, 2)


def test_eval_seed_of_a_calibration_file_with_its_own_seed_is_refused(tmp_path):
    """The in-domain ``eval.seed`` follows the same rule as the shift sets: not the calibration file's seed."""
    cal = tmp_path / "cal.yaml"
    cal.write_text(yaml.safe_dump({"kind": "synthetic", "n": 4, "seed": 7}))
    p = tmp_path / "r.yaml"
    rec = {"format_version": 2, "stages": [{"kind": "fold_bn"}], "calibration": str(cal), "eval": {"n": 8, "seed": 7}}
    p.write_text(yaml.safe_dump(rec))
    with pytest.raises(UserError, match=r"r.yaml.*eval.seed 7 renders the calibration images \(.*cal.yaml\)"):
        load_recipe(p)
    rec["eval"]["seed"] = 8
    p.write_text(yaml.safe_dump(rec))
    assert load_recipe(p).eval.seed == 8
