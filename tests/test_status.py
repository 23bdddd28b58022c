"""The status derivation (daemon.status) on its own: no threads, no clocks, no sources."""

from __future__ import annotations

import dataclasses

import pytest

from daemon.capture import SourceState
from daemon.features import ErrorCode, FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.status import LoopStatus, derive, status_text

TRACKED = TargetFeatures(0, TargetStatus.TRACKING, True, cx_px=100.0, cy_px=80.0)
LOST = TargetFeatures(1, TargetStatus.LOST, False, reason="lost")
ALL_WELL = LoopStatus(source_state=SourceState.OK, stale=False, paused=False, bad="",
                      calibration_loaded=True, deadline_missed=False, reload_failed=False,
                      outputs_failing=False)


def test_all_well_is_valid_with_the_expected_flags() -> None:
    d = derive((TRACKED,), ALL_WELL)
    want = (StatusFlags.RUNNING | StatusFlags.SOURCE_OK | StatusFlags.TARGET_ACQUIRED
            | StatusFlags.CALIBRATION_LOADED | StatusFlags.FEATURES_VALID)
    assert d.flags == want and d.error == ErrorCode.NONE
    assert d.targets == (TRACKED,)


@pytest.mark.parametrize(
    ("change", "reason", "flag"),
    [
        ({"stale": True}, "stale", StatusFlags.DATA_STALE),
        ({"paused": True}, "paused", StatusFlags.PAUSED),
        ({"bad": "frame 3 could not be decoded"}, "bad frame", StatusFlags.ERROR),
        ({"source_state": SourceState.LOST}, "source lost", StatusFlags.ERROR),
        ({"source_state": SourceState.STARTING}, "starting", StatusFlags.RUNNING),
    ],
)
def test_fail_safe_every_doubt_clears_valid(change: dict, reason: str,
                                           flag: StatusFlags) -> None:
    d = derive((TRACKED, LOST), dataclasses.replace(ALL_WELL, **change))
    assert not d.flags & StatusFlags.FEATURES_VALID
    assert d.flags & flag
    assert not any(t.valid for t in d.targets)
    assert d.targets[0].reason == reason
    assert d.targets[1] == LOST  # an invalid target keeps its own reason
    source_ok = change.get("source_state", SourceState.OK) == SourceState.OK and \
        not change.get("stale")
    assert bool(d.flags & StatusFlags.SOURCE_OK) == source_ok


def test_tracking_lost_and_acquired_flags_follow_the_targets() -> None:
    d = derive((LOST,), ALL_WELL)
    assert d.flags & StatusFlags.TRACKING_LOST and not d.flags & StatusFlags.TARGET_ACQUIRED
    assert not d.flags & StatusFlags.FEATURES_VALID
    assert derive((), ALL_WELL).flags & StatusFlags.TARGET_ACQUIRED == 0


@pytest.mark.parametrize(
    ("change", "error"),
    [
        ({"source_state": SourceState.LOST, "bad": "x", "reload_failed": True},
         ErrorCode.SOURCE_LOST),
        ({"bad": "x", "reload_failed": True, "outputs_failing": True}, ErrorCode.BAD_FRAME),
        ({"reload_failed": True, "outputs_failing": True}, ErrorCode.CONFIG_RELOAD_FAILED),
        ({"outputs_failing": True}, ErrorCode.OUTPUT_FAILED),
    ],
)
def test_error_code_priority(change: dict, error: ErrorCode) -> None:
    d = derive((TRACKED,), dataclasses.replace(ALL_WELL, **change))
    assert d.error == error and d.flags & StatusFlags.ERROR


def test_errors_that_do_not_concern_the_image_keep_the_target_valid() -> None:
    """A refused reload or a failing output sets ERROR; the features themselves stay valid."""
    d = derive((TRACKED,), dataclasses.replace(ALL_WELL, reload_failed=True,
                                               deadline_missed=True, calibration_loaded=False))
    assert d.flags & StatusFlags.FEATURES_VALID and d.flags & StatusFlags.DEADLINE_MISSED
    assert not d.flags & StatusFlags.CALIBRATION_LOADED


def _fv(targets: tuple[TargetFeatures, ...]) -> FeatureVector:
    return FeatureVector(seq=1, heartbeat=1, t_capture_s=0.0, t_publish_s=0.0, wall_time_s=0.0,
                         flags=StatusFlags.RUNNING, error_code=ErrorCode.NONE, proc_ms=1.0,
                         latency_ms=2.0, dropped_frames=0, deadline_misses=0,
                         profile="default", targets=targets, desired={})


def test_status_text_names_what_is_wrong() -> None:
    assert status_text(25.0, 12.34, _fv((TRACKED,)), SourceState.OK, "", False, False) == \
        "25.0 fps; latency 12.3 ms; target 0 tracking"
    text = status_text(0.0, None, _fv((LOST,)), SourceState.LOST, "/dev/video0 gone", True,
                       True)
    assert text == ("0.0 fps; no frames; target 1 lost (not valid); "
                    "source lost: /dev/video0 gone; paused; config reload refused")
    assert "no target" in status_text(1.0, None, None, SourceState.STARTING, "", False, False)


def test_simulated_and_a_failing_log_are_flagged_without_touching_validity() -> None:
    d = derive((TRACKED,), dataclasses.replace(ALL_WELL, simulated=True))
    assert d.flags & StatusFlags.SIMULATED and d.flags & StatusFlags.FEATURES_VALID
    assert d.error == ErrorCode.NONE and not d.flags & StatusFlags.ERROR
    d = derive((TRACKED,), dataclasses.replace(ALL_WELL, log_failed=True))
    assert d.flags & StatusFlags.LOG_FAILED and d.flags & StatusFlags.FEATURES_VALID
    assert d.error == ErrorCode.LOG_FAILED and d.flags & StatusFlags.ERROR
    # the other errors say more about the data: they come first
    d = derive((TRACKED,), dataclasses.replace(ALL_WELL, log_failed=True, reload_failed=True))
    assert d.error == ErrorCode.CONFIG_RELOAD_FAILED and d.flags & StatusFlags.LOG_FAILED
    assert not derive((TRACKED,), ALL_WELL).flags & (StatusFlags.SIMULATED
                                                     | StatusFlags.LOG_FAILED)


def test_new_bits_come_after_the_old_ones() -> None:
    """Bit numbers are the register map's contract: new ones are added, never renumbered."""
    assert StatusFlags.PAUSED == 1 << 9
    assert (StatusFlags.SIMULATED, StatusFlags.LOG_FAILED) == (1 << 10, 1 << 11)


def test_status_text_says_simulated_and_a_failing_log() -> None:
    fv = dataclasses.replace(_fv((TRACKED,)), feature_log_lost_lines=42,
                             flags=StatusFlags.RUNNING | StatusFlags.SIMULATED
                             | StatusFlags.LOG_FAILED)
    text = status_text(25.0, 12.0, fv, SourceState.OK, "", False, False)
    assert text.endswith("; simulated source; feature log failing (42 lines lost)")
