"""Long stages speak in a log: throttled plain lines without a terminal, a tqdm bar on one (murso_edge.progress)."""

import io
import re

import numpy as np
import pytest

from murso_edge.errors import UserError
from murso_edge.progress import INTERVAL_ENV, Progress, clock_text, say, track

# the documented form: "<stage>: <done>/<total> <unit> (<pct> %)[, <key> <value>]..., elapsed h:mm:ss[, ETA h:mm:ss]"
LINE = re.compile(
    r"^(?P<stage>[^:]+): (?P<done>\d+)/(?P<total>\d+) (?P<unit>\w[\w ]*) \((?P<pct>\d+) %\)"
    r"(?P<stats>(, [a-z_]+ [-+0-9.e]+)*)"
    r"(, elapsed (?P<elapsed>\d+:\d\d:\d\d)(, ETA (?P<eta>\d+:\d\d:\d\d))?"
    r"|, done in (?P<done_in>\d+:\d\d:\d\d)|, stopped after (?P<stopped>\d+:\d\d:\d\d))$"
)


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _seconds(hms: str) -> int:
    h, m, s = (int(v) for v in hms.split(":"))
    return 3600 * h + 60 * m + s


def _lines(stream: io.StringIO) -> list[re.Match]:
    out = []
    for ln in stream.getvalue().splitlines():
        m = LINE.match(ln)
        assert m, f"not of the documented form: {ln!r}"
        out.append(m)
    return out


def test_plain_lines_are_throttled_and_give_done_total_and_eta():
    clock, stream = FakeClock(), io.StringIO()
    p = Progress("qat", 100, stream=stream, interval=10, clock=clock)
    clock.t += 4
    p.update(10)  # the first unit of work: the first line (10 images in 4 s -> 90 left at 2.5 img/s = 36 s)
    clock.t += 6
    p.update(15)  # 6 s after the first line: not due
    clock.t += 5
    p.update(25, {"loss": 0.5})  # 11 s: due; 50 images in 15 s -> 50 left at 3.33 img/s = 15 s
    clock.t += 105
    p.update(50)  # reached the total: the closing line reports it, no "ETA 0" line
    p.close()
    p.close()  # idempotent
    lines = _lines(stream)
    assert [(m["done"], m["total"]) for m in lines] == [("10", "100"), ("50", "100"), ("100", "100")]
    first, mid, last = lines
    assert first["stage"] == "qat" and first["unit"] == "images" and first["elapsed"] == "0:00:04"
    assert _seconds(first["eta"]) == 36 and first["stats"] == ""
    assert mid["pct"] == "50" and _seconds(mid["elapsed"]) == 15 and _seconds(mid["eta"]) == 15
    assert mid["stats"] == ", loss 0.5"
    assert last["done_in"] == "0:02:00" and last["stats"] == ", loss 0.5"


def test_eta_of_a_resumed_run_counts_only_this_runs_rate():
    clock, stream = FakeClock(), io.StringIO()
    p = Progress("train", 1000, initial=600, stream=stream, interval=0, clock=clock)
    clock.t += 20
    p.update(100)  # 100 images in 20 s -> 300 left take 60 s (not 700 in 20 s)
    m = _lines(stream)[-1]
    assert (m["done"], m["pct"], _seconds(m["eta"])) == ("700", "70", 60)


def test_stats_callable_is_evaluated_only_when_a_line_is_printed():
    calls = []

    def stats():
        calls.append(1)
        return {"esa": 0.125}

    clock, stream = FakeClock(), io.StringIO()
    p = Progress("evaluate", 10, stream=stream, interval=15, clock=clock)
    for _ in range(9):
        clock.t += 1
        p.update(1, stats)
    assert calls == [1]  # the first line only: 8 s more, interval 15: nothing printed, nothing computed
    clock.t += 20
    p.update(1, stats)
    p.close()
    last = stream.getvalue().splitlines()[-1]
    assert len(calls) == 2 and last.startswith("evaluate: 10/10 images (100 %), esa 0.125, done in")


def test_interval_from_the_environment(monkeypatch):
    monkeypatch.setenv(INTERVAL_ENV, "0")
    stream = io.StringIO()
    with Progress("equalize calibration pass", 4, stream=stream) as p:
        for _ in range(3):
            p.update(1)
    assert [m["done"] for m in _lines(stream)] == ["1", "2", "3", "3"]  # every update, then the last line
    for bad in ("soon", "-1", "nan"):
        monkeypatch.setenv(INTERVAL_ENV, bad)
        with pytest.raises(UserError, match=rf"{INTERVAL_ENV}='{bad}': expected a number of seconds >= 0"):
            Progress("x", 1, stream=io.StringIO())


def test_default_interval_is_15_s(monkeypatch):
    monkeypatch.delenv(INTERVAL_ENV, raising=False)
    clock, stream = FakeClock(), io.StringIO()
    p = Progress("x", 100, stream=stream, clock=clock)
    clock.t += 1
    p.update(1)  # the first line
    clock.t += 14.9
    p.update(1)
    clock.t += 0.2
    p.update(1)
    assert [m["done"] for m in _lines(stream)] == ["1", "3"]


def test_disabled_and_follower_ranks_print_nothing(monkeypatch):
    stream = io.StringIO()
    with Progress("train", 10, stream=stream, disable=True) as p:
        p.update(10)
        p.write("row")
    monkeypatch.setenv("RANK", "1")  # a torchrun follower: rank 0 speaks for the job
    with Progress("qat calibrate (min/max)", 10, stream=stream, interval=0) as p:
        p.update(10)
    assert stream.getvalue() == ""
    monkeypatch.setenv("RANK", "0")
    with Progress("qat calibrate (min/max)", 10, stream=stream, interval=0) as p:
        p.update(10)
    assert stream.getvalue().count("qat calibrate (min/max): ") == 1  # all at once: only the last line


def test_a_stage_that_ends_short_of_its_total_says_so():
    clock, stream = FakeClock(), io.StringIO()
    with pytest.raises(RuntimeError), Progress("calibrate int8", 256, stream=stream, interval=60, clock=clock) as p:
        clock.t += 7
        p.update(96)
        raise RuntimeError("the quantizer failed")
    last = _lines(stream)[-1]
    assert (last["done"], last["pct"], last["stopped"], last["done_in"]) == ("96", "38", "0:00:07", None)


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_a_tqdm_bar_not_lines():
    stream = Tty()
    with Progress("calibrate int8", 8, stream=stream) as p:
        p.update(8, {"loss": 1.0})
    out = stream.getvalue()
    assert "calibrate int8:" in out and "0/8" in out and "|" in out and "\r" in out  # a bar, redrawn in place
    assert not any(LINE.match(ln) for ln in out.replace("\r", "\n").splitlines())


def test_track_counts_items_after_the_consumer_is_done_with_them():
    clock, stream = FakeClock(), io.StringIO()
    batches = [np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((2, 3))]
    for _ in track(batches, "bias_correction calibration pass", 10, stream=stream, interval=5, clock=clock):
        clock.t += 5  # the work on each batch happens between two yields
    assert [(m["done"], m["elapsed"] or m["done_in"]) for m in _lines(stream)] == [
        ("4", "0:00:05"),
        ("8", "0:00:10"),
        ("10", "0:00:15"),
    ]


def test_clock_text():
    got = (clock_text(0), clock_text(59.6), clock_text(3661), clock_text(-3))
    assert got == ("0:00:00", "0:01:00", "1:01:01", "0:00:00")


def _hamilton(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


@pytest.mark.parametrize("deg", [0.0, 10.0])
def test_evaluation_lines_show_the_running_esa(capsys, monkeypatch, deg):
    """An evaluation without a terminal prints lines on stderr with done/total and the ESA so far: a predictor
    that returns the labels rotated by ``deg`` (exact positions) scores that angle in radians."""
    from murso_edge.data.geometry import Camera
    from murso_edge.data.synthetic import SyntheticDataset
    from murso_edge.evaluate import predict_dataset
    from murso_edge.model.checkpoint import Preprocessing

    monkeypatch.setenv(INTERVAL_ENV, "0")
    data = SyntheticDataset(5, 6, Camera.speed().resized(32, 20))
    labels = iter([data[i] for i in range(6)])
    half = np.radians(deg) / 2
    r = np.array([[np.cos(half), np.sin(half), 0.0, 0.0]])

    def rotated(x):
        s = [next(labels) for _ in range(len(x))]
        return _hamilton(np.stack([v.q for v in s]), r), np.stack([v.t for v in s])

    pre = Preprocessing(input_width=32, input_height=20)
    predict_dataset(rotated, data, pre, batch_size=2, progress="evaluate fp32")
    lines = [LINE.match(ln) for ln in capsys.readouterr().err.splitlines()]
    assert all(lines) and [m["done"] for m in lines] == ["2", "4", "6"]
    assert lines[0]["eta"] is not None and lines[-1]["done_in"]
    for m in lines:
        ((key, value),) = re.findall(r", ([a-z_]+) ([-+0-9.e]+)", m["stats"])
        assert key == "esa" and float(value) == pytest.approx(np.radians(deg), abs=1e-3)


def test_a_stage_that_fails_before_any_work_prints_nothing():
    """A command that refuses its first image prints its one error line alone: no progress line before it."""
    stream = io.StringIO()
    with pytest.raises(UserError), Progress("evaluate", 4, stream=stream, interval=0):
        raise UserError("img0.png: 20000x20000 pixels")
    assert stream.getvalue() == ""


def test_say_announces_a_step_that_cannot_count_its_work(monkeypatch):
    stream = io.StringIO()
    say("qat: converting and exporting model_qat.onnx", stream=stream)
    monkeypatch.setenv("RANK", "1")
    say("a follower's line", stream=stream)
    assert stream.getvalue() == "qat: converting and exporting model_qat.onnx\n"
