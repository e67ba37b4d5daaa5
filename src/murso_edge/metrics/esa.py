"""ESA pose score (Kelvins SPEED challenge), as defined in docs/reference/esa-score.md.

Every compression stage is judged by how much it moves these numbers, so the float model, the int8 artifact and the
board runtime all go through this one function.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from murso_edge.errors import BadDataError

SPEEDPLUS_ET_FLOOR = 0.002173
SPEEDPLUS_EQ_FLOOR_DEG = 0.169  # not confirmed by the organisers (reference notes)
DEFAULT_DISTANCE_EDGES = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0, float("inf"))


def check_poses(q: np.ndarray, t: np.ndarray, what: str, positive_distance: bool = False) -> None:
    """Refuse poses an ESA score would silently turn into NaN: non-finite values, a zero quaternion, zero distance.

    ``abs(nan - 1) > tol`` is False, so finiteness must be tested explicitly. The message names the image index and
    how many images are affected; callers that know file names say which.
    """
    q, t = np.asarray(q, dtype=np.float64), np.asarray(t, dtype=np.float64)
    if q.ndim != 2 or q.shape[-1] != 4 or t.ndim != 2 or t.shape[-1] != 3 or len(q) != len(t):
        raise ValueError(f"{what}: expected quaternions (N, 4) and positions (N, 3), got {q.shape} and {t.shape}")
    checks = (
        (~(np.isfinite(q).all(axis=1) & np.isfinite(t).all(axis=1)), "is not finite (NaN/Inf)"),
        (np.linalg.norm(np.nan_to_num(q), axis=1) < 1e-12, "has a zero quaternion"),
    )
    if positive_distance:
        checks += ((np.linalg.norm(np.nan_to_num(t), axis=1) <= 0, "has a zero position (distance 0)"),)
    for bad, problem in checks:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise BadDataError(
                f"{what} pose of image {i} {problem}: q={q[i].tolist()}, t={t[i].tolist()} ({int(bad.sum())} images)"
            )


def orientation_error(q_true: np.ndarray, q_pred: np.ndarray) -> np.ndarray:
    """Per-image angle (radians) between orientations, ``2 arccos |<q, q_hat>|``; sign of q is irrelevant."""
    qt = np.asarray(q_true, dtype=np.float64)
    qp = np.asarray(q_pred, dtype=np.float64)
    qt = qt / np.linalg.norm(qt, axis=-1, keepdims=True)
    qp = qp / np.linalg.norm(qp, axis=-1, keepdims=True)
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(qt * qp, axis=-1)), 0.0, 1.0))


def position_error(t_true: np.ndarray, t_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-image (relative error ``||t - t_hat|| / ||t||``, absolute error in metres)."""
    tt = np.asarray(t_true, dtype=np.float64)
    abs_err = np.linalg.norm(tt - np.asarray(t_pred, dtype=np.float64), axis=-1)
    return abs_err / np.linalg.norm(tt, axis=-1), abs_err


def esa_score(
    q_true: np.ndarray,
    t_true: np.ndarray,
    q_pred: np.ndarray,
    t_pred: np.ndarray,
    speedplus_floors: bool = False,
) -> dict[str, Any]:
    """Mean ESA score and its parts over N images.

    Returns ``esa``, ``e_q_deg``, ``e_q_rad``, ``e_t_rel``, ``e_t_m``, ``n_images`` (means) and ``per_image``
    arrays (``score``, ``e_q``, ``e_t``, ``e_t_m``). With ``speedplus_floors`` errors below the SPEED+ ground-truth
    precision are set to 0 before averaging, as in the 2021 challenge. Non-finite or degenerate poses raise
    :class:`~murso_edge.errors.BadDataError` (a ``ValueError``) instead of giving ``ESA = nan``.
    """
    check_poses(q_true, t_true, "ground-truth", positive_distance=True)
    check_poses(q_pred, t_pred, "predicted")
    e_q = orientation_error(q_true, q_pred)
    e_t, e_t_m = position_error(t_true, t_pred)
    if len(e_q) == 0:
        raise ValueError("esa_score needs at least one image")
    if speedplus_floors:
        e_q = np.where(np.rad2deg(e_q) < SPEEDPLUS_EQ_FLOOR_DEG, 0.0, e_q)
        e_t = np.where(e_t < SPEEDPLUS_ET_FLOOR, 0.0, e_t)
    score = e_q + e_t
    return {
        "esa": float(score.mean()),
        "e_q_deg": float(np.rad2deg(e_q).mean()),
        "e_q_rad": float(e_q.mean()),
        "e_q_deg_median": float(np.rad2deg(np.median(e_q))),
        "e_t_rel": float(e_t.mean()),
        "e_t_m": float(e_t_m.mean()),
        "n_images": int(len(score)),
        "per_image": {"score": score, "e_q": e_q, "e_t": e_t, "e_t_m": e_t_m},
    }


def distance_breakdown(
    t_true: np.ndarray, result: dict[str, Any], edges: tuple[float, ...] = DEFAULT_DISTANCE_EDGES
) -> list[dict[str, Any]]:
    """Mean errors per distance bin (the paper's "error by distance" figure), empty bins left out."""
    dist = np.linalg.norm(np.asarray(t_true, dtype=np.float64), axis=-1)
    per = result["per_image"]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (dist >= lo) & (dist < hi)
        if not sel.any():
            continue
        rows.append(
            {
                "range_m": [lo, hi if np.isfinite(hi) else None],
                "n_images": int(sel.sum()),
                "esa": float(per["score"][sel].mean()),
                "e_q_deg": float(np.rad2deg(per["e_q"][sel]).mean()),
                "e_t_rel": float(per["e_t"][sel].mean()),
                "e_t_m": float(per["e_t_m"][sel].mean()),
            }
        )
    return rows


def g_factor(esa_real: float, esa_synthetic: float) -> float:
    """Generalisation factor of the paper: ``E_real / E_synthetic``."""
    return esa_real / esa_synthetic


def summary(result: dict[str, Any]) -> dict[str, Any]:
    """The JSON-serialisable means of :func:`esa_score` (per-image arrays dropped)."""
    return {k: v for k, v in result.items() if k != "per_image"}
