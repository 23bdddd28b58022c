"""``sonotrackd devices``: the V4L2 capture devices of this machine, the configured one marked.

For each node: card name, driver, bus, USB vendor:product, and the formats and frame sizes it
offers (queried with the V4L2 ioctls). A node that cannot be queried (permissions, busy) is
still listed, with the reason. A machine without any says so plainly.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from daemon.config import REPO_DEFAULT_PATH, Settings, load_settings
from daemon.drivers.usb import VideoNode, list_video_nodes
from daemon.errors import SourceError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", metavar="FILE", help="configuration whose source.v4l2 device is marked"
    )


def _is_configured(node: VideoNode, settings: Settings) -> bool:
    c = settings.source.v4l2
    if c.usb_id:
        return node.usb_id == c.usb_id.lower() and node.index == 0
    try:
        return os.path.realpath(c.device) == os.path.realpath(node.device)
    except OSError:
        return False


def describe(nodes: list[VideoNode], settings: Settings, query=None) -> list[str]:
    """The report's lines (``query(path) -> DeviceInfo`` reads formats; default: the ioctls)."""
    if query is None:
        from daemon.drivers.v4l2 import query_device as query
    c = settings.source.v4l2
    wanted = c.usb_id or c.device
    in_use = settings.source.kind == "v4l2"
    lines: list[str] = []
    if not nodes:
        lines.append("no V4L2 capture devices found on this machine "
                     "(nothing under /sys/class/video4linux)")
    found_configured = False
    for node in nodes:
        mark = _is_configured(node, settings)
        found_configured |= mark
        head = f"{'*' if mark else ' '} {node.device}  {node.name or '(no name)'}"
        details = [d for d in (node.bus, f"USB {node.usb_id}" if node.usb_id else "") if d]
        if details:
            head += f"  [{', '.join(details)}]"
        lines.append(head)
        try:
            info = query(node.device)
        except SourceError as err:
            lines.append(f"    cannot query: {err}")
            continue
        lines.append(f"    driver {info.driver}, card {info.card!r}, bus {info.bus_info}")
        if not info.capture:
            lines.append("    not a capture node (metadata or output)")
            continue
        if not info.formats:
            lines.append("    offers no capture formats")
        for fmt in info.formats:
            sizes = ", ".join(fmt.sizes) if fmt.sizes else "sizes not listed"
            lines.append(f"    {fmt.fourcc} ({fmt.description}): {sizes}")
    use = "in use" if in_use else f"not in use: source.kind = {settings.source.kind!r}"
    state = "marked *" if found_configured else "not present"
    lines.append(f"configured grabber: {wanted} ({use}); {state}")
    return lines


def run(args: argparse.Namespace) -> int:
    path = Path(args.config) if args.config else (
        REPO_DEFAULT_PATH if REPO_DEFAULT_PATH.exists() else None
    )
    settings = load_settings(path)
    for line in describe(list_video_nodes(), settings):
        print(line, file=sys.stdout)
    return 0
