"""Deadline accounting, staleness and the WATCHDOG=1 decision, on explicit times."""

from __future__ import annotations

import pytest

from daemon.watchdog import DeadlineWatchdog

P = 0.040  # 25 fps


def wd(interval_s: float | None = 1.0) -> DeadlineWatchdog:
    return DeadlineWatchdog(P, 3, interval_s, now_s=100.0)


def test_timing_and_misses() -> None:
    w = wd()
    t = w.frame_done(t_capture_s=100.000, t_start_s=100.002, t_publish_s=100.010)
    assert t.proc_ms == pytest.approx(8.0) and t.latency_ms == pytest.approx(10.0)
    assert not t.missed and w.deadline_misses == 0
    t = w.frame_done(t_capture_s=100.040, t_start_s=100.041, t_publish_s=100.085)
    assert t.missed and w.deadline_misses == 1 and w.frames == 2
    assert w.missed_recently(100.5) and not w.missed_recently(101.2)


def test_stale_after_the_configured_periods() -> None:
    w = wd()
    assert w.is_stale(100.0)  # no frame yet
    w.frame_done(100.0, 100.0, 100.005)
    assert not w.is_stale(100.0 + 2.9 * P)
    assert w.is_stale(100.0 + 3.1 * P)
    w.reconfigure(P, 5)
    assert not w.is_stale(100.0 + 4.9 * P)


def test_pet_rules() -> None:
    w = wd(interval_s=1.0)
    w.frame_done(100.95, 100.95, 100.96)
    assert not w.should_pet(100.99)  # not due
    assert w.should_pet(101.0)  # due, an on-time frame, fresh
    assert not w.should_pet(101.5)  # next interval not reached
    # an interval where every frame missed its deadline: no ping
    w.frame_done(101.90, 101.90, 101.99)
    assert not w.should_pet(102.0)
    # frames on time again: ping
    w.frame_done(102.00, 102.00, 102.01)
    assert w.should_pet(102.02)
    # an on-time frame, but the source stopped since: stale, no ping
    w.frame_done(102.50, 102.50, 102.51)
    assert not w.should_pet(103.1)
    assert not wd(interval_s=None).should_pet(1e9)  # systemd did not ask


def test_rate_and_recent_latency() -> None:
    w = wd()
    for i in range(25):
        t = 100.0 + i * P
        w.frame_done(t, t, t + 0.003 + 0.001 * (i % 3))
    now = 100.0 + 24 * P + 0.01
    assert w.rate_fps(now) == 25.0
    assert w.recent_latency_ms(now) == pytest.approx(4.0)
    assert w.rate_fps(now + 2.0) == 0.0 and w.recent_latency_ms(now + 2.0) is None
