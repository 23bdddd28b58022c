"""What the loop keeps off its tick: an acquisition job submitted during a tick reaches the
worker only after that tick's vector is out (``Acquisitions.hold`` / ``flush``: the hand-off
wakes the pool's threads and the worker), a job dropped before then is never sent, and the
daemon's heap is frozen before its first frame (``settle_heap``: gen-2 collections skip the start-up
heap). Real pools and the real phantom; no timing is asserted."""

from __future__ import annotations

import gc
from concurrent.futures import Future

import pytest

from daemon import commands as cmd
from daemon.acquirer import Acquisitions
from daemon.config import settings_from_dict
from daemon.drivers.phantom import render
from daemon.features import FeatureVector
from daemon.loop import settle_heap
from daemon.outputs import OutputBase
from daemon.service import Service
from daemon.tracking import TrackingPipeline

pytestmark = pytest.mark.unit

WAIT_S = 60.0  # an upper bound for the worker thread on a loaded machine


def _settings():
    return settings_from_dict({"feature_log": {"enabled": False}, "http": {"enabled": False},
                               "modbus": {"tcp": {"enabled": False}},
                               "source": {"phantom": {"sequence": "distractor"}}}, "test")


def _job(pipeline: TrackingPipeline):
    img, truth = render("distractor", 5, 1)
    t = next(t for t in truth if t.kind == "target")
    return pipeline.seed_job(img, (t.cx_px, t.cy_px), 3)


def test_a_held_job_reaches_the_worker_at_flush_and_is_adopted() -> None:
    pipeline = TrackingPipeline(_settings())
    acq = Acquisitions(pipeline, kind="thread")
    try:
        acq.hold = True
        assert acq.submit(_job(pipeline), "seed")
        assert acq.busy("seed") and acq.in_flight(3)  # counted as under way at once
        placeholder = acq._pending[0].future
        assert acq._executor is None and not placeholder.running()  # nothing woken yet
        acq.hold = False
        acq.flush()
        sent = acq._pending[0].future
        assert sent is not placeholder and acq._executor is not None
        sent.result(WAIT_S)
        assert acq.adopt_ready(0.0 + acq._pending[0].t_submit_s) == 1
        assert 3 in pipeline.targets
    finally:
        acq.close()


def test_a_job_cancelled_while_held_is_never_sent() -> None:
    pipeline = TrackingPipeline(_settings())
    acq = Acquisitions(pipeline, kind="thread")
    try:
        acq.hold = True
        acq.submit(_job(pipeline), "seed")
        acq.cancel(3)
        acq.hold = False
        acq.flush()
        assert acq._executor is None and not acq.busy()
    finally:
        acq.close()


class _Spy(OutputBase):
    """Notes, at each publication, how many jobs the acquisitions still hold back."""

    name = "spy"

    def __init__(self, acq: Acquisitions) -> None:
        self.acq = acq
        self.held_at_publish: list[list[Future]] = []

    def publish(self, fv: FeatureVector) -> None:
        self.held_at_publish.append([p.future for p in self.acq._unsent])


def test_the_loop_sends_a_seed_job_after_publishing_the_tick_that_submitted_it() -> None:
    svc = Service(_settings())
    svc.acquisitions.kind = "thread"
    spy = _Spy(svc.acquisitions)
    svc.fanout.outputs.append(spy)
    svc.start()
    try:
        for _ in range(200):  # a good frame first (a seed needs its image)
            if svc.tick() is not None and svc.loop.last_frame is not None:
                break
        assert svc.loop.last_frame is not None
        truth = next(t for t in svc.loop.last_frame.truth if t.kind == "target")
        svc.commands.submit(cmd.AcquireSeed(truth.cx_px, truth.cy_px, 0))
        before = len(spy.held_at_publish)
        svc.tick()
        held = spy.held_at_publish[before:]
        assert [len(h) for h in held] == [1]  # the vector went out with the job held back
        assert not svc.acquisitions._unsent  # ... and the job went to the worker right after
        fut = svc.acquisitions._pending[0].future
        assert fut is not held[0][0]
        fut.result(WAIT_S)
    finally:
        svc.request_stop()
        svc.close()


def test_settle_heap_freezes_what_is_alive() -> None:
    try:
        assert settle_heap() > 0
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_a_service_started_for_the_daemon_freezes_its_heap_before_the_first_frame() -> None:
    for daemon in (False, True):
        svc = Service(_settings())
        try:
            svc.start(freeze_heap=daemon)
            assert svc.loop.last_fv is None  # before any frame
            assert (gc.get_freeze_count() > 0) is daemon
        finally:
            gc.unfreeze()
            svc.request_stop()
            svc.close()
