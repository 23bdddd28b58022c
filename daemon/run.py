"""``sonotrackd run``: the real-time tracking daemon (see ``daemon.service``).

Signals: SIGTERM/SIGINT stop the loop (exit 0 within a second); SIGHUP reloads the
configuration file (a bad one is refused and the running configuration stays).
"""

from __future__ import annotations

import argparse
import logging
import signal
from typing import Any

from daemon.argtypes import floats
from daemon.config import REPO_DEFAULT_PATH, find_config, load_settings
from daemon.initialtargets import with_seeds
from daemon.logsetup import setup_logging

log = logging.getLogger("sonotrack.service")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", metavar="FILE",
        help="configuration file (TOML); default: $SONOTRACK_CONFIG, else "
        "/etc/sonotrack/sonotrack.toml, else the built-in defaults",
    )
    parser.add_argument(
        "--record", metavar="DIR", help="record the frames and features into DIR from the start"
    )
    parser.add_argument(
        "--seed", action="append", metavar="X,Y", type=floats(2, "--seed"),
        help="acquire a target at this point (frame px) on the first frame; repeat for "
             "several (they replace [[tracking.initial_targets]])",
    )


def run(args: argparse.Namespace) -> int:
    from daemon.service import Service

    path, origin = find_config(args.config)
    if path is None and REPO_DEFAULT_PATH.exists():
        path = REPO_DEFAULT_PATH  # the built-in defaults as a file: SIGHUP re-reads it
    settings = with_seeds(load_settings(path), getattr(args, "seed", None))
    setup_logging(settings.logging.level)
    service = Service(settings, config_path=path, record_dir=args.record)
    log.info("configuration: %s (%s)", path or "<built-in default>", origin)

    def on_stop(signum: int, _frame: Any) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        service.request_stop()

    def on_hup(_signum: int, _frame: Any) -> None:
        service.request_reload()

    previous = {
        s: signal.signal(s, h)
        for s, h in ((signal.SIGTERM, on_stop), (signal.SIGINT, on_stop), (signal.SIGHUP, on_hup))
    }
    try:
        service.start(freeze_heap=True)  # gc.freeze the start-up heap (the daemon's own process)
        service.run()
    finally:
        service.close()
        for s, h in previous.items():
            signal.signal(s, h)
    return 0
