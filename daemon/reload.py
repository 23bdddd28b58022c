"""A reload (SIGHUP) that never stalls the loop: prepared off it, swapped in between ticks.

Off the loop's thread (``prepare``): the file read and validated, the source built if
``[source]`` changed, the tracker with its new parameters, and every changed output section's
new output built and started beside the old one (``outputs.plan_outputs``). Between two ticks
(``commit``, cheap): the new settings, tracker, source and outputs swapped in. Off the loop
again: the old outputs stopped, and a section whose new output needs what the old one holds
(the same port) handed over: the old closed, then the new started (or the old settings again
if it cannot). A file that fails validation is refused with one line and the running
configuration stays; an output that cannot start leaves the old one serving, and the reload
counts as failed (ERROR bit, ``CONFIG_RELOAD_FAILED``) until a good one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from daemon.config import load_settings, settings_checksum
from daemon.errors import SonotrackError
from daemon.frames import FrameSource
from daemon.logsetup import set_level
from daemon.outputs import Output, OutputPlan, hand_over, plan_outputs, stop_outputs, swap
from daemon.sources import build_source

if TYPE_CHECKING:
    from daemon.config import SettingsBase as Settings
    from daemon.service import Service

log = logging.getLogger("sonotrack.service")

#: the configuration sections the tracker's parameters come from (a change drops the
#: acquisitions under way: they were computed with the old parameters)
TRACKER_SECTIONS = ("snake", "preprocess", "potential", "tracking", "roi", "target")


@dataclass(slots=True)
class PreparedReload:
    """What a reload built off the loop: the settings, the source and tracker if they changed,
    the outputs started beside the old ones; or why the file is refused."""

    path: Path | None
    error: SonotrackError | None = None
    settings: Any = None
    source: tuple[FrameSource, dict[str, Any]] | None = None
    tracker: Any = None
    plan: OutputPlan | None = None


class Reloader:
    """The reloads of one ``Service``: ``reload()`` at once, or ``begin()`` (SIGHUP in the
    service's ``run``) with ``between_ticks()`` called by the loop's thread."""

    def __init__(self, svc: Service) -> None:
        self.svc = svc
        #: work handed to the loop's thread by the reload's threads, run between two ticks
        self._between: deque[Callable[[], None]] = deque()
        self._reload_thread: threading.Thread | None = None
        self._reload_again = False

    def join(self, timeout_s: float) -> None:
        """Wait for a reload under way, then run what it handed to the loop."""
        t_end = time.monotonic() + timeout_s
        while self._reload_thread is not None and time.monotonic() < t_end:
            t = self._reload_thread
            t.join(max(t_end - time.monotonic(), 0.0))
            self.between_ticks()
            if self._reload_thread is t and not t.is_alive():
                break
        self.between_ticks()

    def reload(self) -> bool:
        """Re-read the configuration file now, on the caller's thread (the outputs still start
        beside the old ones); refuse a bad one (one line), keep the old one."""
        self.svc.notifier.reloading()
        try:
            prep = self._prepare_reload(self.svc.config_path)
            gone = self._commit_reload(prep)
            if gone is None:
                return False
            assert prep.plan is not None
            svc = self.svc
            settings, missed = hand_over(svc.fanout, svc.commands, prep.plan, lambda fn: fn())
            stop_outputs(gone, svc.fanout)
            self._finish_reload(prep, settings, missed)
            return True
        finally:
            self.svc.notifier.ready(self.svc.loop.status_text(time.monotonic()))

    def between_ticks(self) -> None:
        """Run what the reload's threads handed to the loop (swaps: cheap)."""
        while self._between:
            self._between.popleft()()

    def begin(self) -> None:
        """SIGHUP in ``run``: prepare in a thread; the loop swaps between ticks when ready."""
        if self._reload_thread is not None:
            self._reload_again = True  # one more after this one: the file changed again
            return
        self.svc.notifier.reloading()
        path = self.svc.config_path

        def prepare() -> None:
            prep = self._prepare_reload(path)
            self._between.append(lambda: self._swap_prepared(prep))

        self._reload_thread = threading.Thread(target=prepare, name="reload", daemon=True)
        self._reload_thread.start()

    def _swap_prepared(self, prep: PreparedReload) -> None:
        """On the loop: swap; then stop the old outputs and hand over ports in a thread."""
        gone = self._commit_reload(prep)
        if gone is None:
            self._reload_done()
            return
        plan = prep.plan
        assert plan is not None

        def after() -> None:
            svc = self.svc
            stop_outputs(gone, svc.fanout)
            settings, missed = hand_over(svc.fanout, svc.commands, plan, self._between.append)
            self._between.append(lambda: (self._finish_reload(prep, settings, missed),
                                          self._reload_done()))

        self._reload_thread = threading.Thread(target=after, name="reload", daemon=True)
        self._reload_thread.start()

    def _reload_done(self) -> None:
        self._reload_thread = None
        self.svc.notifier.ready(self.svc.loop.status_text(time.monotonic()))
        if self._reload_again:
            self._reload_again = False
            self.svc.request_reload()

    def _prepare_reload(self, path: Path | None) -> PreparedReload:
        """The slow part, off the loop: read, validate, build the source, tracker, outputs."""
        old = self.svc.settings
        try:
            new = load_settings(path)
            source_change = new.source != old.source or new.loop.fps != old.loop.fps
            source = build_source(new, path) if source_change else None
            prepare = getattr(self.svc.pipeline, "prepare", None)
            tracker = prepare(new) if prepare is not None else None
            if prepare is None:
                self.svc.pipeline.reconfigure(new)  # a pipeline without the two steps
        except SonotrackError as err:
            return PreparedReload(path, error=err)
        plan = plan_outputs(self.svc.fanout, self.svc.commands, new, old)
        return PreparedReload(path, None, new, source, tracker, plan)

    def _commit_reload(self, prep: PreparedReload) -> list[Output] | None:
        """Between two ticks (cheap): take the new settings, tracker, source and outputs in;
        the old outputs are returned for stopping off the loop. None: refused."""
        if prep.error is not None or prep.plan is None:
            self._refuse(prep.error or SonotrackError("reload not prepared"))
            return None
        old, new = self.svc.settings, prep.plan.settings
        if prep.tracker is not None:
            self.svc.pipeline.use_prepared(new, prep.tracker)
        if any(getattr(new, k, None) != getattr(old, k, None) for k in TRACKER_SECTIONS):
            self.svc.acquisitions.cancel(None)
        if new.calibration.active != old.calibration.active:
            self.svc.pipeline.select_profile(new.calibration.active)
        self.svc.control.profile = getattr(self.svc.pipeline, "profile", new.calibration.active)
        set_level(new.logging.level)
        self.svc.watchdog.reconfigure(1.0 / new.loop.fps, new.loop.stale_periods)
        if prep.source is not None:
            self.svc.feed.replace(*prep.source)
        gone = swap(self.svc.fanout, prep.plan)
        self.svc.control.watch_recording()  # a restarted status page follows the recording too
        self.svc._use(new)
        return gone

    def _finish_reload(self, prep: PreparedReload, settings: Settings,
                       missed: list[str]) -> None:
        """After the handover (on the loop): the settings really in force, the reload's line."""
        assert prep.plan is not None
        if settings is not self.svc.settings and settings != self.svc.settings:
            self.svc._use(settings)
        # parts that could not take the new settings: the reload counts as failed (ERROR bit,
        # CONFIG_RELOAD_FAILED) until a good one, and the settings say what really runs
        missed = prep.plan.missed + missed
        self.svc.control.watch_recording()
        self.svc.loop.reload_failed = bool(missed)
        self._log_reloaded(prep.path, missed)

    def _log_reloaded(self, path: Path | None, missed: list[str]) -> None:
        checksum = settings_checksum(self.svc.settings)
        where, profile = path or "<built-in default>", self.svc.control.profile
        if missed:
            log.error("configuration reloaded from %s except the %s (checksum %08x, profile %r)",
                      where, " and the ".join(missed), checksum, profile)
        else:
            log.info("configuration reloaded from %s (checksum %08x, profile %r)",
                     where, checksum, profile)
        self.svc.fanout.event("reload", config=str(path or ""), config_checksum=checksum,
                          profile=profile)

    def _refuse(self, err: Exception) -> None:
        self.svc.loop.reload_failed = True
        log.error("configuration reload refused, the running configuration stays: %s", err)
        self.svc.fanout.event("reload_refused", error=str(err))

