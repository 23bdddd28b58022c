"""Status derivation: flags, error code and target validity from the loop's state.

Pure functions of plain values (no threads, no clocks): what every output says about one
vector follows from here, so the fail-safe rules (stale is invalid, paused is invalid, a bad
frame is invalid) can be tested on their own.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from daemon.capture import SourceState
from daemon.features import ErrorCode, FeatureVector, StatusFlags, TargetFeatures, TargetStatus


@dataclass(frozen=True)
class LoopStatus:
    """What the loop knows at one vector, besides its targets."""

    source_state: str  # daemon.capture.SourceState value
    stale: bool  # no fresh frame behind the data
    paused: bool  # tracking suspended by the operator
    bad: str  # why this frame is not usable ("" when it is)
    calibration_loaded: bool
    deadline_missed: bool  # a deadline was missed recently
    reload_failed: bool
    outputs_failing: bool
    simulated: bool = False  # the source driver declares its frames simulated (the phantom)
    log_failed: bool = False  # the feature log cannot write or lost lines recently
    #: deadlines are being missed (not one late frame: watchdog.deadlines_failing)
    deadline_failing: bool = False


@dataclass(frozen=True)
class Derived:
    flags: StatusFlags
    error: ErrorCode
    targets: tuple[TargetFeatures, ...]


def invalid(targets: tuple[TargetFeatures, ...], reason: str) -> tuple[TargetFeatures, ...]:
    """The targets with their valid bit cleared for ``reason`` (the invalid ones as they are)."""
    return tuple(
        dataclasses.replace(t, valid=False, reason=reason) if t.valid else t for t in targets
    )


def derive(targets: tuple[TargetFeatures, ...], s: LoopStatus) -> Derived:
    """Flags, error code and the targets as published (invalid unless all is well)."""
    flags = StatusFlags.RUNNING
    source_ok = s.source_state == SourceState.OK and not s.stale
    if source_ok:
        flags |= StatusFlags.SOURCE_OK
    if s.stale:
        flags |= StatusFlags.DATA_STALE
    if any(t.status in (TargetStatus.TRACKING, TargetStatus.ACQUIRING) for t in targets):
        flags |= StatusFlags.TARGET_ACQUIRED
    if any(t.status == TargetStatus.LOST for t in targets):
        flags |= StatusFlags.TRACKING_LOST
    if s.paused:
        flags |= StatusFlags.PAUSED
    if s.calibration_loaded:
        flags |= StatusFlags.CALIBRATION_LOADED
    if s.deadline_missed:
        flags |= StatusFlags.DEADLINE_MISSED
    if s.simulated:
        flags |= StatusFlags.SIMULATED
    if s.log_failed:
        flags |= StatusFlags.LOG_FAILED
    if not source_ok or s.paused or s.bad:
        why = "paused" if s.paused else ("bad frame" if s.bad else
                                         "stale" if s.stale else str(s.source_state))
        targets = invalid(targets, why)
    if any(t.valid for t in targets):
        flags |= StatusFlags.FEATURES_VALID
    error = ErrorCode.NONE
    if s.source_state == SourceState.LOST:
        error = ErrorCode.SOURCE_LOST
    elif s.bad:
        error = ErrorCode.BAD_FRAME
    elif s.reload_failed:
        error = ErrorCode.CONFIG_RELOAD_FAILED
    elif s.outputs_failing:
        error = ErrorCode.OUTPUT_FAILED
    elif s.log_failed:
        error = ErrorCode.LOG_FAILED
    elif s.deadline_failing:  # the least of the errors: the values are late, not wrong
        error = ErrorCode.DEADLINE
    if error != ErrorCode.NONE:
        flags |= StatusFlags.ERROR
    return Derived(flags, error, targets)


def status_text(
    rate_fps: float,
    latency_ms: float | None,
    last: FeatureVector | None,
    source_state: str,
    source_error: str,
    paused: bool,
    reload_failed: bool,
) -> str:
    """The one-line state for systemd's STATUS= and the periodic log summary."""
    if last is None or not last.targets:
        targets = "no target"
    else:
        targets = ", ".join(
            f"target {t.target_id} {t.status}{'' if t.valid else ' (not valid)'}"
            for t in last.targets
        )
    parts = [f"{rate_fps:.1f} fps",
             f"latency {latency_ms:.1f} ms" if latency_ms is not None else "no frames"]
    parts.append(targets)
    if source_state != SourceState.OK:
        parts.append(f"{source_state}: {source_error}" if source_error else str(source_state))
    if paused:
        parts.append("paused")
    if reload_failed:
        parts.append("config reload refused")
    if last is not None and last.flags & StatusFlags.SIMULATED:
        parts.append("simulated source")
    if last is not None and last.flags & StatusFlags.LOG_FAILED:
        parts.append(f"feature log failing ({last.feature_log_lost_lines} lines lost)")
    return "; ".join(parts)
