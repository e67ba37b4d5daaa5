"""Score Kelvins submission CSVs: against SPEED labels, or pose by pose against another run's CSV."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from murso_edge.data.speed import check_filename, label_pose, read_label_entries
from murso_edge.errors import BadDataError, UserError
from murso_edge.io import note_input
from murso_edge.metrics.esa import esa_score, summary


def _submission_text(path: Path) -> str:
    """The file as text, refusing binary content (NUL bytes) and non-UTF-8 data with one line."""
    if not path.is_file():
        raise UserError(f"{path}: submission file not found")
    data = path.read_bytes()
    if b"\x00" in data:
        raise BadDataError(f"{path}: binary file, not a submission CSV")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise BadDataError(f"{path}: not a UTF-8 text file (byte {exc.start}); expected a submission CSV") from None


def _pose_row(row: list[str], where: str) -> tuple[np.ndarray, np.ndarray]:
    if len(row) != 8:
        raise UserError(f"{where}: expected 8 columns (filename, qw, qx, qy, qz, x, y, z), got {len(row)}")
    try:
        vals = np.array([float(v) for v in row[1:]])
    except ValueError:
        raise UserError(f"{where}: non-numeric pose") from None
    if not np.isfinite(vals).all():
        raise BadDataError(f"{where}: pose is not finite (NaN/Inf): {row[1:]}")
    if np.linalg.norm(vals[:4]) < 1e-12:
        raise BadDataError(f"{where}: zero quaternion")
    return vals[:4], vals[4:]


def read_submission(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Rows of a Kelvins CSV by file name; refuses binary files, short rows, NaN/Inf, zero quaternions, duplicates."""
    path = Path(path)
    note_input(path)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    rows = csv.reader(io.StringIO(_submission_text(path), newline=""))
    try:
        for i, row in enumerate(rows):
            if not row:
                continue
            where = f"{path}: row {i + 1} ({row[0]})"
            if row[0] in out:
                raise UserError(f"{where}: duplicate file name")
            out[row[0]] = _pose_row(row, where)
    except csv.Error as exc:
        raise UserError(f"{path}: line {rows.line_num}: not CSV ({exc})") from None
    if not out:
        raise UserError(f"{path}: empty submission")
    return out


def read_labels(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """SPEED-format labels by file name, validated like the SPEED reader (names, finiteness, unit norm)."""
    path = Path(path)
    note_input(path)
    if not path.is_file():
        raise UserError(f"{path}: label file not found")
    lab: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for i, e in enumerate(read_label_entries(path)):
        where = f"{path}: entry {i}"
        if not isinstance(e, dict) or "filename" not in e:
            raise UserError(f"{where}: missing key 'filename'")
        name = check_filename(e["filename"], where)
        where += f" ({name})"
        if name in lab:
            raise UserError(f"{where}: duplicate file name")
        lab[name] = label_pose(e, where)
    return lab


def _paired(a: dict, b: dict, what: Path) -> list[str]:
    names = sorted(a)
    missing = [n for n in names if n not in b]
    if missing:
        raise UserError(f"{what}: no entry for {missing[0]!r} ({len(missing)} missing)")
    return names


def score_submission(path: Path, labels: Path) -> dict[str, Any]:
    sub = read_submission(path)
    lab = read_labels(Path(labels))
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
