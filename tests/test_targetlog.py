"""The journal's history of a target: one line when it is lost (with the reason), one when it
is tracked again, and a loss that repeats for the same reason only once at INFO."""

from __future__ import annotations

import logging

from daemon.features import TargetFeatures, TargetStatus
from daemon.targetlog import TargetLog


def _t(status: TargetStatus, valid: bool = False, reason: str = "", tid: int = 0
       ) -> TargetFeatures:
    return TargetFeatures(tid, status, valid, reason=reason)


def test_lost_once_told_again_when_tracked_and_a_repeat_is_debug(caplog) -> None:
    log = TargetLog()
    caplog.set_level(logging.DEBUG, "sonotrack.service")
    seq = [
        _t(TargetStatus.TRACKING, True),
        _t(TargetStatus.LOST, reason="target contrast faded"),
        _t(TargetStatus.LOST, reason="target contrast faded"),  # the same loss, a frame on
        _t(TargetStatus.ACQUIRING),
        _t(TargetStatus.LOST, reason="grown into a touching neighbour"),
        _t(TargetStatus.ACQUIRING),
        _t(TargetStatus.LOST, reason="grown into a touching neighbour"),  # a repeat
        _t(TargetStatus.TRACKING, False),
        _t(TargetStatus.TRACKING, True),
        _t(TargetStatus.TRACKING, True),
    ]
    for t in seq:
        log.note([t])
    lines = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert lines == [
        ("INFO", "target 0 lost: target contrast faded"),
        ("INFO", "target 0 lost: grown into a touching neighbour"),
        ("DEBUG", "target 0 lost again: grown into a touching neighbour"),
        ("INFO", "target 0 tracked again"),
    ]


def test_a_released_id_given_to_a_new_target_starts_afresh(caplog) -> None:
    log = TargetLog()
    caplog.set_level(logging.INFO, "sonotrack.service")
    log.note([_t(TargetStatus.LOST, reason="lost")])
    log.note([])  # released
    log.note([_t(TargetStatus.TRACKING, True)])  # a new target 0: nothing to say
    log.note([_t(TargetStatus.LOST, reason="lost")])  # its own first loss is told
    assert [r.getMessage() for r in caplog.records] == ["target 0 lost: lost"] * 2
