"""Score Kelvins submission CSVs: against SPEED labels, or pose by pose against another run's CSV."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from murso_edge.errors import UserError
from murso_edge.metrics.esa import esa_score, summary


def read_submission(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    if not path.is_file():
        raise UserError(f"{path}: submission file not found")
    out = {}
    with path.open(newline="") as f:
        for i, row in enumerate(csv.reader(f)):
            if len(row) != 8:
                raise UserError(f"{path}: row {i + 1}: expected 8 columns (filename, qw, qx, qy, qz, x, y, z)")
            try:
                vals = np.array([float(v) for v in row[1:]])
            except ValueError:
                raise UserError(f"{path}: row {i + 1}: non-numeric pose") from None
            out[row[0]] = (vals[:4], vals[4:])
    if not out:
        raise UserError(f"{path}: empty submission")
    return out


def _paired(a: dict, b: dict, what: Path) -> list[str]:
    names = sorted(a)
    missing = [n for n in names if n not in b]
    if missing:
        raise UserError(f"{what}: no entry for {missing[0]!r} ({len(missing)} missing)")
    return names


def score_submission(path: Path, labels: Path) -> dict[str, Any]:
    sub = read_submission(path)
    try:
        entries = json.loads(labels.read_text())
    except (OSError, json.JSONDecodeError):
        raise UserError(f"{labels}: not a readable label JSON") from None
    lab = {}
    for e in entries:
        qk = "q_vbs2tango" if "q_vbs2tango" in e else "q_vbs2tango_true"
        lab[e["filename"]] = (np.array(e[qk], float), np.array(e["r_Vo2To_vbs_true"], float))
    names = _paired(sub, lab, labels)
    res = esa_score(
        np.stack([lab[n][0] for n in names]),
        np.stack([lab[n][1] for n in names]),
        np.stack([sub[n][0] for n in names]),
        np.stack([sub[n][1] for n in names]),
    )
    return summary(res)


def compare_submissions(path: Path, reference: Path) -> dict[str, Any]:
    """How far two runs' poses are apart: max per-pose angle and position differences, and the ESA between them."""
    a, b = read_submission(path), read_submission(reference)
    names = _paired(a, b, reference)
    qa, ta = np.stack([a[n][0] for n in names]), np.stack([a[n][1] for n in names])
    qb, tb = np.stack([b[n][0] for n in names]), np.stack([b[n][1] for n in names])
    res = esa_score(qb, tb, qa, ta)
    sign = np.where((qa * qb).sum(1, keepdims=True) < 0, -1.0, 1.0)
    return {
        "n_images": len(names),
        "esa_between_runs": res["esa"],
        "max_score_between_runs": float(res["per_image"]["score"].max()),
        "max_abs_quaternion_diff": float(np.abs(qa * sign - qb).max()),
        "max_abs_position_diff_m": float(np.abs(ta - tb).max()),
        "max_e_t_rel": float(res["per_image"]["e_t"].max()),
    }
