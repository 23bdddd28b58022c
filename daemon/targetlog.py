"""One log line when a target is lost, and one when it is tracked again: what an integrator
reads in the journal to tell why the VALID bit went down (the per-frame state is on the
page and in the registers; this is the history).

A target that keeps failing the same way (lost, re-acquired, lost again for the same
reason) is told once at INFO, then at DEBUG until the reason changes or it is tracked again.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

from daemon.features import TargetFeatures, TargetStatus

log = logging.getLogger("sonotrack.service")


class TargetLog:
    """Per target: whether it was lost in the last frame, and the loss reason last told at
    INFO (kept until it is valid again)."""

    def __init__(self) -> None:
        self._lost: dict[int, bool] = {}
        self._told: dict[int, str] = {}

    def note(self, targets: Iterable[TargetFeatures]) -> None:
        """Log the transitions of this frame's targets (cheap: two dict look-ups a target).
        A target not among them was released: its id may go to a new one."""
        seen = set()
        for t in targets:
            if t.target_id < 0:
                continue
            seen.add(t.target_id)
            was_lost = self._lost.get(t.target_id, False)
            lost = t.status == TargetStatus.LOST
            if lost and not was_lost:
                reason = t.reason or "no reason given"
                if self._told.get(t.target_id) != reason:
                    self._told[t.target_id] = reason
                    log.info("target %d lost: %s", t.target_id, reason)
                else:
                    log.debug("target %d lost again: %s", t.target_id, reason)
            elif t.valid and t.target_id in self._told:
                del self._told[t.target_id]
                log.info("target %d tracked again", t.target_id)
            self._lost[t.target_id] = lost
        for d in (self._lost, self._told):
            for tid in [k for k in d if k not in seen]:
                del d[tid]
