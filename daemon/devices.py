"""``sonotrackd devices``: the capture devices of this machine, the configured one marked.

Each source driver that can enumerate its devices reports them (``SourceDriver.devices``):
for V4L2, each node with its card name, driver, bus, USB vendor:product, and the formats and
frame sizes it offers. A node that cannot be queried (permissions, busy) is still listed,
with the reason. A machine without any says so plainly.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from daemon import registry
from daemon.config import REPO_DEFAULT_PATH, load_settings


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", metavar="FILE", help="configuration whose source.v4l2 device is marked"
    )


def run(args: argparse.Namespace) -> int:
    path = Path(args.config) if args.config else (
        REPO_DEFAULT_PATH if REPO_DEFAULT_PATH.exists() else None
    )
    settings = load_settings(path)
    for driver in registry.source_drivers().values():
        if driver.devices is not None:
            for line in driver.devices(settings):
                print(line, file=sys.stdout)
    return 0
