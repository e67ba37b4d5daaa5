"""Progress of long stages: a tqdm bar on a terminal, a plain line now and then where there is none (a CI log).

Why: tqdm with ``disable=None`` hides its bar when stderr is not a terminal, so a QAT recipe run under CI printed
nothing for twenty minutes and could not be told from a hung one. Every stage that can run for more than a few
seconds reports through :class:`Progress`; on a terminal that is a tqdm bar (statistics in its postfix), elsewhere
a line on stderr of the form::

    qat: 0/4800 images (0 %), elapsed 0:00:00
    qat: 320/4800 images (7 %), loss_ori 2.131, loss_pos 0.0412, elapsed 0:00:16, ETA 0:03:44
    qat: 4800/4800 images (100 %), loss_ori 1.982, loss_pos 0.0391, done in 0:04:02

a first line when the first unit of work is done (not before: a command that refuses its first image prints its
one error line alone), then at most one line every ``MURSO_EDGE_PROGRESS_INTERVAL`` seconds
(default 15; 0 prints on every update), and a last line when it ends (``stopped after`` instead of ``done in``
when it ends short of its total: an error, or a stage that needed fewer). The ETA assumes the rate so far holds.
Follower ranks of a torchrun job (``RANK`` > 0) print nothing: rank 0 speaks for the job.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, TextIO, TypeVar

from murso_edge.errors import UserError

INTERVAL_ENV = "MURSO_EDGE_PROGRESS_INTERVAL"
DEFAULT_INTERVAL_S = 15.0
BAR_STATS_INTERVAL_S = 0.5  # a bar's postfix (statistics that may cost a little to compute) at most this often

Stats = Mapping[str, Any] | Callable[[], Mapping[str, Any]]
T = TypeVar("T")


def interval_s() -> float:
    """Seconds between two plain progress lines, from ``MURSO_EDGE_PROGRESS_INTERVAL`` (default 15)."""
    raw = os.environ.get(INTERVAL_ENV, "").strip()
    if not raw:
        return DEFAULT_INTERVAL_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0:
        raise UserError(f"environment variable {INTERVAL_ENV}={raw!r}: expected a number of seconds >= 0")
    return value


def clock_text(seconds: float) -> str:
    """``h:mm:ss`` (tqdm's form), whole seconds."""
    s = max(0, int(round(seconds)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _value_text(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


class Progress:
    """``done`` of ``total`` units of one stage, shown as a bar (terminal) or as throttled lines (no terminal).

    ``update(n, stats)`` advances by ``n``; ``stats`` (a mapping, or a callable returning one, evaluated only when
    something is printed) adds ``key value`` pairs such as the running loss. ``disable`` prints nothing (follower
    ranks of a distributed run). ``clock`` and ``stream`` are there for tests."""

    def __init__(
        self,
        desc: str,
        total: int | None,
        unit: str = "images",
        *,
        initial: int = 0,
        disable: bool = False,
        stream: TextIO | None = None,
        interval: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.desc, self.total, self.unit = desc, total, unit
        self.initial = self.done = initial
        self.disable = disable or os.environ.get("RANK", "0") not in ("", "0")
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.stats: Stats = {}
        self.closed = False
        self.t0 = clock()
        self._bar = None
        self._last_stats = -math.inf
        if self.disable:
            return
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(
                total=total, initial=initial, desc=desc, unit=unit, leave=False, file=self.stream, dynamic_ncols=True
            )
        else:
            self.interval = interval if interval is not None else interval_s()
            self._last_line = -math.inf  # the first update prints at once
        self._printed = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None and not self._printed:
            self.closed = True  # failed before any work was done: the error line stands alone
            if self._bar is not None:
                self._bar.close()
            return
        self.close()

    def update(self, n: int = 1, stats: Stats | None = None) -> None:
        """Advance by ``n`` units; print a line when one is due (no terminal)."""
        self.done += n
        if stats is not None:
            self.stats = stats
        if self.disable or self.closed:
            return
        now = self.clock()
        if self._bar is not None:
            if stats is not None and now - self._last_stats >= BAR_STATS_INTERVAL_S:
                self._last_stats = now
                self._bar.set_postfix({k: _value_text(v) for k, v in self._stats().items()}, refresh=False)
            self._bar.update(n)
        elif now - self._last_line >= self.interval and (self.total is None or self.done < self.total):
            self._last_line = now
            self._line(final=False)

    def write(self, text: str) -> None:
        """A message of the stage (a validation row) that does not tear the bar."""
        if self.disable:
            return
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self, stats: Stats | None = None) -> None:
        """The last line (no terminal) or remove the bar; idempotent."""
        if self.closed:
            return
        self.closed = True
        if stats is not None:
            self.stats = stats
        if self.disable:
            return
        if self._bar is not None:
            self._bar.close()
        else:
            self._line(final=True)

    def _stats(self) -> Mapping[str, Any]:
        return self.stats() if callable(self.stats) else self.stats

    def line(self, final: bool = False) -> str:
        """The plain line for the current state (the documented form)."""
        elapsed = self.clock() - self.t0
        head = f"{self.desc}: {self.done}"
        if self.total is not None:
            head += f"/{self.total} {self.unit}"
            if self.total > 0:
                head += f" ({100 * self.done / self.total:.0f} %)"
        else:
            head += f" {self.unit}"
        parts = [head] + [f"{k} {_value_text(v)}" for k, v in self._stats().items()]
        if final:
            short = self.total is not None and self.done < self.total
            parts.append(f"{'stopped after' if short else 'done in'} {clock_text(elapsed)}")
        else:
            parts.append(f"elapsed {clock_text(elapsed)}")
            rate_done = self.done - self.initial
            if self.total is not None and rate_done > 0 and elapsed > 0:
                parts.append(f"ETA {clock_text(elapsed / rate_done * max(0, self.total - self.done))}")
        return ", ".join(parts)

    def _line(self, final: bool) -> None:
        self._printed = True
        print(self.line(final), file=self.stream, flush=True)


def say(text: str, stream: TextIO | None = None) -> None:
    """One line for a step that cannot count its work (a graph export): said before it starts, so a log shows what
    a silent minute is spent on. Above a bar on a terminal; nothing on follower ranks."""
    if os.environ.get("RANK", "0") not in ("", "0"):
        return
    stream = stream if stream is not None else sys.stderr
    if getattr(stream, "isatty", lambda: False)():
        from tqdm import tqdm

        tqdm.write(text, file=stream)
    else:
        print(text, file=stream, flush=True)


def track(
    items: Iterable[T],
    desc: str,
    total: int | None,
    unit: str = "images",
    count: Callable[[T], int] = len,  # type: ignore[assignment]
    **kwargs: Any,
) -> Iterator[T]:
    """Yield ``items`` unchanged while a :class:`Progress` counts ``count(item)`` units of each (``len`` of a
    batch by default); the work done on an item between two yields is part of what the line measures."""
    with Progress(desc, total, unit, **kwargs) as p:
        for item in items:
            yield item
            p.update(count(item))
