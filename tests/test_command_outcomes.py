"""How each command ends (``Control.handle`` -> ``Submitted.report``): the outcomes behind
the Modbus command handshake, with a real tracking pipeline and acquisition worker on phantom
frames; and the DEADLINE error code (``status.derive``)."""

from __future__ import annotations

import dataclasses

import pytest
from conftest import wait_until

from daemon import commands as cmds
from daemon.acquirer import Acquisitions
from daemon.capture import SourceState
from daemon.commands import DONE, Failure, Outcome
from daemon.config import settings_from_dict
from daemon.control import Control
from daemon.drivers.phantom import render
from daemon.features import ErrorCode, StatusFlags
from daemon.outputs import Fanout
from daemon.status import LoopStatus, derive
from daemon.tracking import TrackingPipeline

pytestmark = pytest.mark.unit


def _control(worker: bool) -> tuple[Control, Acquisitions | None]:
    settings = settings_from_dict({"feature_log": {"enabled": False}, "calibration": {
        "active": "a", "profiles": {"a": {"id": 4}, "b": {"id": 9}}}}, "test")
    pipeline = TrackingPipeline(settings)
    control = Control(settings, pipeline, Fanout([]))
    acq = Acquisitions(pipeline) if worker else None
    control.acquisitions = acq
    return control, acq


def _submit(control: Control, c: cmds.Command) -> list[Outcome]:
    got: list[Outcome] = []
    assert control.commands.submit(c, got.append)
    return got


def test_commands_done_between_two_frames_report_at_once() -> None:
    control, _ = _control(worker=False)
    img, _truth = render("tilt", 0, 1)
    cases = [
        (cmds.Pause(), DONE), (cmds.Resume(), DONE), (cmds.SelectProfile("b"), DONE),
        (cmds.SelectProfile("gone"), Failure.NO_SUCH_PROFILE),
        (cmds.StopRecording(), Failure.WRONG_STATE),
        (cmds.Release(None), DONE),
        (cmds.SetDesired(0, (("cx_mm", 3.0),)), DONE),
        (cmds.SetDesired(0, (("cx_mm", float("nan")),)), Failure.ERROR),
    ]
    reports = [_submit(control, c) for c, _want in cases]
    control.handle(img)
    for (c, want), got in zip(cases, reports, strict=True):
        assert len(got) == 1, c
        if want is DONE:
            assert got[0] == DONE, (c, got)
        else:
            assert not got[0].ok and got[0].reason == want and got[0].detail, (c, got)
    assert control.profile == "b" and control.desired == {0: {"cx_mm": 3.0}}


def test_an_acquisition_without_a_frame_fails_with_no_frame() -> None:
    control, _ = _control(worker=True)
    got = _submit(control, cmds.AcquireSeed(10.0, 10.0))
    control.handle(None)
    assert got == [Outcome(False, Failure.NO_FRAME, "no frame yet to acquire on")]


@pytest.mark.parametrize("worker", [True, False], ids=["worker", "on the loop"])
def test_a_seed_is_done_when_its_target_exists_and_fails_where_there_is_none(worker) -> None:
    control, acq = _control(worker)
    img, truth = render("tilt", 0, 1)
    t = next(x for x in truth if x.kind == "target")
    on_target = _submit(control, cmds.AcquireSeed(t.cx_px, t.cy_px))
    nothing = _submit(control, cmds.AcquireSeed(5.0, 5.0))
    try:
        control.handle(img)

        def both_reported() -> bool:
            if acq is not None:
                acq.adopt_ready(0.0)  # as the loop does before each handle
                control.handle(img)
            return bool(on_target and nothing)

        wait_until(both_reported, 20.0, 0.01, "both seeds to report")
        assert on_target == [DONE]
        assert len(nothing) == 1 and not nothing[0].ok
        assert nothing[0].reason == Failure.NOT_FOUND
        assert list(control.pipeline.targets) == [0]  # the first seed, in slot 0
    finally:
        if acq is not None:
            acq.close()


def test_a_seed_into_a_taken_slot_is_done_only_when_it_replaces_the_target() -> None:
    control, acq = _control(worker=True)
    assert acq is not None
    img, truth = render("tilt", 0, 1)
    t = next(x for x in truth if x.kind == "target")

    def outcome_of(c: cmds.Command) -> Outcome:
        got = _submit(control, c)

        def reported() -> bool:
            acq.adopt_ready(0.0)
            control.handle(img)
            return bool(got)

        wait_until(reported, 20.0, 0.01, f"{c} to report")
        return got[0]

    try:
        assert outcome_of(cmds.AcquireSeed(t.cx_px, t.cy_px, 0)) == DONE
        # slot 0 holds a target: a seed there that finds nothing is not done
        assert outcome_of(cmds.AcquireSeed(5.0, 5.0, 0)).reason == Failure.NOT_FOUND
        assert outcome_of(cmds.AcquireSeed(t.cx_px, t.cy_px, 0)) == DONE  # re-seeded
        assert list(control.pipeline.targets) == [0]
    finally:
        acq.close()


def test_a_seed_the_worker_never_answers_times_out() -> None:
    control, acq = _control(worker=True)
    assert acq is not None
    img, _truth = render("tilt", 0, 1)
    got = _submit(control, cmds.AcquireSeed(5.0, 5.0))
    try:
        control.handle(img, now_s=0.0)
        # the worker's answer is never adopted (the loop stalled): the report still comes
        control.handle(img, now_s=1e9)
        assert len(got) == 1 and got[0].reason == Failure.TIMEOUT
    finally:
        acq.close()


def test_a_failing_callback_does_not_stop_the_others() -> None:
    control, _ = _control(worker=False)
    good: list[Outcome] = []

    def broken(_o: Outcome) -> None:
        raise RuntimeError("producer bug")

    control.commands.submit(cmds.Pause(), broken)
    control.commands.submit(cmds.Resume(), good.append)
    control.handle(None)
    assert good == [DONE] and not control.paused


ALL_WELL = LoopStatus(source_state=SourceState.OK, stale=False, paused=False, bad="",
                      calibration_loaded=True, deadline_missed=False, reload_failed=False,
                      outputs_failing=False)


def test_deadlines_being_missed_is_error_code_deadline_the_least_of_the_errors() -> None:
    s = dataclasses.replace(ALL_WELL, deadline_missed=True, deadline_failing=True)
    d = derive((), s)
    assert d.error == ErrorCode.DEADLINE == 3
    assert d.flags & StatusFlags.ERROR and d.flags & StatusFlags.DEADLINE_MISSED
    # one late frame: the bit, not the error
    d = derive((), dataclasses.replace(ALL_WELL, deadline_missed=True))
    assert d.error == ErrorCode.NONE and d.flags & StatusFlags.DEADLINE_MISSED
    assert not d.flags & StatusFlags.ERROR
    for other, code in (({"log_failed": True}, ErrorCode.LOG_FAILED),
                        ({"outputs_failing": True}, ErrorCode.OUTPUT_FAILED),
                        ({"reload_failed": True}, ErrorCode.CONFIG_RELOAD_FAILED)):
        assert derive((), dataclasses.replace(s, **other)).error == code


def test_the_watchdog_says_deadlines_are_failing_only_for_more_than_a_lone_miss() -> None:
    from daemon.watchdog import DeadlineWatchdog

    period = 0.04
    w = DeadlineWatchdog(period, 3, None, 0.0)
    t = 0.0
    for i in range(25):  # one second at 25 fps, one frame late
        t += period
        late = 0.05 if i == 10 else 0.01
        w.frame_done(t - late, t - 0.005, t)
    assert w.missed_recently(t) and not w.deadlines_failing(t)
    for _ in range(6):  # 6 more late frames: 7 of the last 25
        t += period
        w.frame_done(t - 0.05, t - 0.005, t)
    assert w.deadlines_failing(t)
    assert not w.deadlines_failing(t + 2.0)  # a second later, nothing in the window
    slow = DeadlineWatchdog(period, 3, None, 0.0)
    slow.frame_done(0.0, 0.9, 1.0)  # one frame a second, every one late
    assert slow.deadlines_failing(1.0)
