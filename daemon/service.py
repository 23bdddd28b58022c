"""The daemon's lifecycle: build the parts, start, reload (SIGHUP), restart, stop.

The parts, each handed the ones it works with: the ``Feed`` (source, capture thread, slot),
the ``Fanout`` of outputs (every output a driver from the registry, the feature log too),
``Control`` (commands, recording), ``Acquisitions`` (the acquisition worker), the
``RealTimeLoop`` (frame -> track -> publish) and the ``DeadlineWatchdog``. A reload
(``daemon.reload``) re-reads the file off the loop: one that fails validation is refused with
one log line and the running configuration stays (the ERROR bit and ``CONFIG_RELOAD_FAILED``
stay up until a good reload); a changed source is replaced, changed output sections get new
outputs started beside the old ones and swapped in between two ticks. ``daemon.run`` is the
command line face (signals).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from daemon import __version__
from daemon.acquirer import Acquisitions
from daemon.capture import CaptureThread, LatestFrameSlot
from daemon.config import settings_checksum
from daemon.control import Control
from daemon.features import FeatureVector
from daemon.feed import Feed
from daemon.frames import Frame, FrameSource
from daemon.loop import RealTimeLoop, settle_heap
from daemon.memtrim import MemoryTrimmer
from daemon.notify import Notifier, watchdog_interval_s
from daemon.outputs import (
    Fanout,
    Output,
    build_sections,
    identity,
)
from daemon.reload import Reloader
from daemon.sources import CAPTURE_READ_TIMEOUT_S, build_source
from daemon.watchdog import DeadlineWatchdog

if TYPE_CHECKING:
    from daemon.commands import CommandQueue
    from daemon.config import SettingsBase as Settings

__all__ = ["Service", "build_source"]

log = logging.getLogger("sonotrack.service")

class Service:
    """Build, ``start()``, ``run()``, ``close()``.

    ``pipeline``, ``source`` and ``notifier`` can be given (tests wrap the real ones), and
    ``outputs`` replaces the configured outputs; by default all are built from ``settings``.
    """

    def __init__(
        self,
        settings: Settings,
        *,
        config_path: str | Path | None = None,
        pipeline: Any = None,
        source: FrameSource | None = None,
        capture_options: dict[str, Any] | None = None,
        outputs: list[Output] | None = None,
        notifier: Notifier | None = None,
        record_dir: str | None = None,
    ) -> None:
        self.settings = settings
        self.config_path = Path(config_path) if config_path is not None else None
        if pipeline is None:
            from daemon.tracking import TrackingPipeline

            pipeline = TrackingPipeline(settings)
        self.pipeline = pipeline
        if source is None:
            source, opts = build_source(settings, self.config_path)
            capture_options = {**opts, **(capture_options or {})}
        self.feed = Feed(source, capture_options or {"read_timeout_s": CAPTURE_READ_TIMEOUT_S})
        self.fanout = Fanout(outputs)
        if outputs is None:
            for section, out in build_sections(settings):
                self.fanout.outputs.append(out)
                self.fanout.sections[id(out)] = section
        self.notifier = notifier if notifier is not None else Notifier()
        self.control = Control(settings, pipeline, self.fanout)
        self.acquisitions = Acquisitions(pipeline)
        self.control.acquisitions = self.acquisitions
        self.watchdog = DeadlineWatchdog(1.0 / settings.loop.fps, settings.loop.stale_periods,
                                         watchdog_interval_s(), time.monotonic())
        self.loop = RealTimeLoop(settings, pipeline, self.feed, self.fanout, self.control,
                                 self.watchdog, self.notifier, self.acquisitions)
        self._record_dir = record_dir
        self._stop = threading.Event()
        self._reload = threading.Event()
        self._started = False
        self._trimmer: MemoryTrimmer | None = None
        self.reloader = Reloader(self)

    # ------------------------------------------------------------------ the parts' state
    @property
    def commands(self) -> CommandQueue:
        return self.control.commands

    @property
    def capture(self) -> CaptureThread:
        return self.feed.capture

    @property
    def slot(self) -> LatestFrameSlot:
        return self.feed.slot

    @property
    def dropped_frames(self) -> int:
        return self.feed.dropped_frames

    @property
    def ready(self) -> bool:
        return self.loop.ready

    @property
    def last_fv(self) -> FeatureVector | None:
        return self.loop.last_fv

    @property
    def _last_frame(self) -> Frame | None:
        return self.loop.last_frame

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # ------------------------------------------------------------------ life
    def start(self, freeze_heap: bool = False) -> None:
        """Start the outputs (the feature log first), the recording if asked, the capture;
        ``freeze_heap`` (the daemon's own process): ``gc.freeze`` what start-up built, before
        the first frame (``daemon.loop.settle_heap``)."""
        log.info(
            "sonotrack %s starting: source %s, %g fps, tracker budget %g ms, config %s "
            "(checksum %08x)",
            __version__, getattr(self.feed.source, "name", "?"), self.settings.loop.fps,
            self.settings.loop.budget_ms, self.config_path or "<built-in default>",
            settings_checksum(self.settings),
        )
        self.fanout.start(self.commands)
        self._started = True
        self.fanout.event("start", version=__version__, config=str(self.config_path or ""),
                          config_checksum=settings_checksum(self.settings))
        if self._record_dir:
            self.control.start_recording(self._record_dir)
        self.notifier.status("starting: waiting for the first frame")
        self.acquisitions.start()
        if freeze_heap:
            log.debug("heap settled: %d objects frozen", settle_heap())
            self._trimmer = MemoryTrimmer()  # the daemon's own process: give free memory back
            self._trimmer.start()
        self.feed.start()

    def request_stop(self) -> None:
        self._stop.set()
        self.feed.wake()

    def request_reload(self) -> None:
        self._reload.set()
        self.feed.wake()

    def tick(self) -> FeatureVector | None:
        return self.loop.tick(self._stop.is_set)

    def run(self, max_ticks: int | None = None) -> None:
        """The loop; returns after ``request_stop`` (or ``max_ticks`` iterations)."""
        ticks = 0
        while not self._stop.is_set():
            if self._reload.is_set():
                self._reload.clear()
                self.reloader.begin()
            self.reloader.between_ticks()
            self.tick()
            ticks += 1
            if max_ticks is not None and ticks >= max_ticks:
                break

    def close(self) -> None:
        """Stop everything, in order: notify, capture, worker, outputs (feature log last)."""
        self.notifier.stopping()
        self._stop.set()
        if self._trimmer is not None:
            self._trimmer.stop()
        if not self.feed.stop(1.0):
            log.warning("capture thread did not stop within 1 s")
        self.acquisitions.close()
        self.reloader.join(10.0)  # outputs it started are stopped with the others
        w = self.watchdog
        if self._started:
            self.fanout.event("stop", frames=w.frames, deadline_misses=w.deadline_misses,
                              dropped_frames=self.dropped_frames, heartbeat=self.loop.heartbeat,
                              lost_before=self.fanout.lost_before())
            self.fanout.stop()
        self.notifier.close()
        if self._started:  # a start that failed says why itself (the CLI's error line)
            log.info("stopped after %d frames: %d deadline misses, %d dropped frames",
                     w.frames, w.deadline_misses, self.dropped_frames)

    # ------------------------------------------------------------------ reload (SIGHUP)
    def reload(self) -> bool:
        """Re-read the configuration file now (``daemon.reload``); False: refused."""
        return self.reloader.reload()

    def _use(self, settings: Settings) -> None:
        """Hand the settings in force to every part (outputs learn the new identity)."""
        self.settings = settings
        self.control.settings = settings
        self.loop.reconfigure(settings)
        self.fanout.set_identity(identity(settings))

