"""Latency measurement: batch 1, interleaved candidates, median of repeated runs (what reports and benchmarks print).

Interleaving (A, B, A, B, ...) means a burst of load on the machine hits every candidate alike, so the ratio is
trustworthy even when the absolute figures wobble.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from murso_edge.progress import Progress


def time_interleaved(
    fns: dict[str, Callable[[], object]], runs: int = 30, warmup: int = 5, progress: str | None = "latency"
) -> dict[str, dict]:
    """Median / p90 / min wall time in milliseconds of each zero-argument callable. ``progress`` names the
    progress bar / lines (murso_edge.progress; None: silent), updated between timed calls, never inside one."""
    with Progress(progress or "latency", (warmup + runs) * len(fns), "runs", disable=not progress) as bar:
        for _ in range(warmup):
            for fn in fns.values():
                fn()
                bar.update(1)
        samples: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(runs):
            for k, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                samples[k].append((time.perf_counter() - t0) * 1e3)
                bar.update(1)
    return {
        k: {
            "median_ms": float(np.median(v)),
            "p90_ms": float(np.percentile(v, 90)),
            "min_ms": float(np.min(v)),
            "runs": runs,
        }
        for k, v in samples.items()
    }
