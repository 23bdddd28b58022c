"""Auto-acquisition (``loop.auto_acquire``) off the loop's thread of control.

When no target is tracked, the (slow) search runs in the acquisition worker
(``daemon.acquirer``) at most every ``AUTO_ACQUIRE_INTERVAL_S`` so the loop keeps its deadline;
the loop adopts the region found between frames. With a source read as fast as possible (no
clock to keep) it runs in the loop on the frame at hand.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from typing import Any

from daemon.errors import SonotrackError

log = logging.getLogger("sonotrack.service")

#: seconds between two background auto-acquisition attempts
AUTO_ACQUIRE_INTERVAL_S = 0.5


def yield_to_the_loop() -> None:
    """Lower the calling (worker) thread below the loop: under SCHED_RR/FIFO one step of
    real-time priority (or normal scheduling), otherwise a higher nice value. Best effort."""
    try:
        policy = os.sched_getscheduler(0)  # Linux: 0 is the calling thread
        if policy in (os.SCHED_RR, os.SCHED_FIFO):
            prio = os.sched_getparam(0).sched_priority
            if prio > 1:
                os.sched_setscheduler(0, policy, os.sched_param(prio - 1))
            else:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        else:
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + 5, 19))
    except (OSError, AttributeError):
        pass


class AutoAcquirer:
    """Starts a search for a target when none is tracked; ``busy`` while it runs. The search
    is a job of ``acquisitions`` (``daemon.acquirer``): the loop adopts what it finds."""

    def __init__(self, pipeline: Any, acquisitions: Any = None) -> None:
        self.pipeline = pipeline
        self.acquisitions = acquisitions
        self.enabled = True
        self.wanted = 1  # targets to find (``tracking.auto_targets``)
        self._next_s = 0.0
        #: told ``("auto_in_loop", {})`` of a search run right here (the recording's journal)
        self.on_event: Callable[[str, dict[str, Any]], None] | None = None

    def busy(self) -> bool:
        return self.acquisitions is not None and self.acquisitions.busy("auto")

    def maybe_start(self, image: Any, now_s: float, in_loop: bool) -> None:
        """Search on ``image`` if due and no target is tracked (``in_loop``: right here)."""
        if not self.enabled or now_s < self._next_s or self.busy():
            return
        if len(list(getattr(self.pipeline, "targets", []))) >= self.wanted:
            return
        if self.acquisitions is not None and self.acquisitions.busy():
            return  # a seed or a re-acquisition is under way: its region is not yet known
        self._next_s = now_s + AUTO_ACQUIRE_INTERVAL_S
        if in_loop or self.acquisitions is None:
            self._acquire(image)
            return
        try:
            self.acquisitions.submit(self.pipeline.seed_job(image, None), "auto", now_s)
        except (SonotrackError, ValueError) as err:
            log.warning("auto-acquisition failed: %s", err)

    def join(self, timeout_s: float) -> None:
        """Kept for callers of the thread this used to run (the worker is closed elsewhere)."""

    def _acquire(self, image: Any) -> None:
        if self.on_event is not None:
            self.on_event("auto_in_loop", {})
        try:
            found = self.pipeline.auto_acquire(image)
        except (SonotrackError, ValueError) as err:
            log.warning("auto-acquisition failed: %s", err)
            return
        if found is not None:
            log.info("target %d acquired automatically", found.target_id)
