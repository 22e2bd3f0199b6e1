"""Progress lines (toil/progress.py): count, rate and ETA, throttled plain lines off a terminal."""

import logging

import pytest

from toil.progress import Progress, format_duration


class Clock:
    def __init__(self, step):
        self.t, self.step = 0.0, step

    def __call__(self):
        self.t += self.step
        return self.t


def lines(caplog):
    return [r.getMessage() for r in caplog.records if r.name == "toil.progress"]


def test_plain_lines_every_tenth_with_count_rate_and_eta(caplog):
    with caplog.at_level(logging.INFO, logger="toil.progress"):
        with Progress("oracle calls", total=100, mode="plain", clock=Clock(0.01)) as bar:
            for _ in range(100):
                bar.advance()
    out = lines(caplog)
    assert out[0] == "oracle calls: 0/100 (0%), elapsed 0 s started"
    assert len(out) == 1 + 9 + 1  # the start, every 10%, the end
    assert out[1].startswith("oracle calls: 10/100 (10%)") and "ETA" in out[1] and "/s" in out[1]
    assert out[-1].startswith("oracle calls: 100/100, done in") and "ETA" not in out[-1]


def test_slow_items_are_reported_every_ten_seconds_not_only_every_tenth(caplog):
    with caplog.at_level(logging.INFO, logger="toil.progress"):
        bar = Progress("coverage pass 1", total=1000, mode="plain", clock=Clock(4.0)).start()
        for _ in range(9):
            bar.advance()
        bar.close()
    out = lines(caplog)
    # the clock moves 4 s per read (two reads per advance): a line at least every 10 s
    assert 3 <= len(out) - 2 <= 9
    assert "ETA" in out[1] and out[1].startswith("coverage pass 1: ")


def test_rate_and_eta_are_right():
    bar = Progress("x", total=10, mode="off", clock=Clock(1.0)).start()  # start at t = 1
    for _ in range(4):
        bar.advance()  # reads the clock only when drawing: off draws nothing
    bar.clock = lambda: 3.0  # 4 items in 2 s
    assert bar.rate == pytest.approx(2.0) and bar.eta_s == pytest.approx(3.0)
    assert "ETA 3 s" in bar.line()


def test_an_unknown_total_shows_the_count_and_rate_only(caplog):
    with caplog.at_level(logging.INFO, logger="toil.progress"):
        with Progress("rollouts", mode="plain", every_s=0.0, clock=Clock(1.0)) as bar:
            bar.advance(3)
    out = lines(caplog)
    assert out[1].startswith("rollouts: 3,") and "ETA" not in out[1] and "%" not in out[1]


def test_a_phase_below_min_total_and_mode_off_say_nothing(caplog):
    with caplog.at_level(logging.INFO, logger="toil.progress"):
        with Progress("one call", total=1, min_total=2, mode="plain") as bar:
            bar.advance()
        with Progress("quiet", total=5, mode="off") as bar:
            bar.advance(5)
    assert lines(caplog) == []


def test_an_interrupted_phase_says_where_it_stopped(caplog):
    with caplog.at_level(logging.INFO, logger="toil.progress"):
        with pytest.raises(KeyboardInterrupt):
            with Progress("oracle calls", total=30, mode="plain") as bar:
                bar.advance(7)
                raise KeyboardInterrupt
    assert lines(caplog)[-1] == "oracle calls: stopped at 7/30"


def test_iterate_advances_once_per_item_and_closes(caplog):
    with caplog.at_level(logging.INFO, logger="toil.progress"):
        items = list(Progress("evaluation rollouts", total=3, mode="plain").iterate("abc"))
    assert items == ["a", "b", "c"] and lines(caplog)[-1].startswith("evaluation rollouts: 3/3, done in")


def test_bad_mode_and_total_are_one_line_errors(monkeypatch):
    monkeypatch.setenv("TOIL_PROGRESS", "fancy")
    with pytest.raises(ValueError, match="TOIL_PROGRESS='fancy'.*auto, plain, live, off"):
        Progress("x", total=3)
    with pytest.raises(ValueError, match="total=-1"):
        Progress("x", total=-1, mode="plain")


def test_durations_read_well():
    assert (format_duration(12.4), format_duration(185), format_duration(3725)) == ("12 s", "3 min 05 s",
                                                                                     "1 h 02 min")


def test_a_long_item_is_not_silent(caplog):
    """One item that takes longer than every_s: the line again, with the item it is on (real clock)."""
    import time

    with caplog.at_level(logging.INFO, logger="toil.progress"):
        with Progress("coverage pass 1", total=3, every_s=0.2, mode="plain") as bar:
            bar.advance()
            time.sleep(0.9)
            bar.advance(2)
    waiting = [line for line in lines(caplog) if line.endswith("on item 2")]
    assert len(waiting) >= 2 and all("ETA" in line for line in waiting)
