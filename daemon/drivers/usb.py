"""USB look-up of a frame grabber: vendor:product -> video node (sysfs), presence and reset (pyusb).

Video nodes are renumbered when a grabber is re-plugged, so a configured ``usb_id`` is mapped
to its current ``/dev/videoN`` on every open. The mapping reads sysfs only: each
``/sys/class/video4linux/videoN/device`` links into the USB interface, whose parent USB device
directory holds ``idVendor`` and ``idProduct``. A grabber often has several nodes (capture,
metadata, VBI); the capture node has ``index`` 0.

The sysfs root is ``/sys`` unless ``SONOTRACK_SYSFS_ROOT`` names another tree (tests, and
containers that mount the host's sysfs elsewhere).

A reset (``usb.core.Device.reset``) needs write access to ``/dev/bus/usb/BBB/DDD`` (a udev rule
for the service's group); after it the device re-enumerates and its node may change.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

from daemon.errors import SourceError

log = logging.getLogger(__name__)

_USB_ID = re.compile(r"^([0-9a-fA-F]{4}):([0-9a-fA-F]{4})$")


@dataclass(frozen=True, slots=True)
class VideoNode:
    """One V4L2 node as sysfs describes it."""

    device: str  # /dev/videoN
    name: str  # the driver's card name
    index: int  # 0: the capture node of its device
    bus: str  # "usb 1-2" / "pci 0000:00:14.0" / "" when unknown
    usb_id: str | None  # "1b71:3002" for USB devices


def sysfs_root() -> str:
    """Where sysfs is: ``$SONOTRACK_SYSFS_ROOT`` or ``/sys``."""
    return os.environ.get("SONOTRACK_SYSFS_ROOT") or "/sys"


def parse_usb_id(text: str) -> tuple[int, int]:
    """``"1b71:3002"`` -> ``(0x1b71, 0x3002)``; SourceError naming the text otherwise."""
    m = _USB_ID.match(text.strip())
    if not m:
        raise SourceError(f"USB id {text!r}: expected vendor:product as 4+4 hex digits")
    return int(m.group(1), 16), int(m.group(2), 16)


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def _usb_parent(device_dir: Path) -> Path | None:
    """The USB device directory (with idVendor) above a V4L2 node's ``device`` link."""
    try:
        d = device_dir.resolve(strict=True)
    except OSError:
        return None
    for p in (d, *d.parents):
        if (p / "idVendor").is_file() and (p / "idProduct").is_file():
            return p
        if p.name in ("devices", "sys", "/"):
            break
    return None


def _bus_of(device_dir: Path, usb_dir: Path | None) -> str:
    if usb_dir is not None:
        return f"usb {usb_dir.name}"
    try:
        d = device_dir.resolve(strict=True)
    except OSError:
        return ""
    subsystem = d / "subsystem"
    kind = subsystem.resolve().name if subsystem.exists() else ""
    return f"{kind} {d.name}".strip()


def list_video_nodes(sysfs_root: str | Path = "/sys") -> list[VideoNode]:
    """Every V4L2 node the kernel reports, in number order (empty when there are none)."""
    cls = Path(sysfs_root) / "class" / "video4linux"
    if not cls.is_dir():
        return []
    nodes = []
    for entry in cls.iterdir():
        m = re.fullmatch(r"video(\d+)", entry.name)
        if not m:
            continue
        usb_dir = _usb_parent(entry / "device")
        usb_id = None
        if usb_dir is not None:
            usb_id = f"{_read(usb_dir / 'idVendor').lower()}:{_read(usb_dir / 'idProduct').lower()}"
        idx = _read(entry / "index")
        nodes.append(
            VideoNode(
                device=f"/dev/{entry.name}",
                name=_read(entry / "name"),
                index=int(idx) if idx.isdigit() else 0,
                bus=_bus_of(entry / "device", usb_dir),
                usb_id=usb_id,
            )
        )
    return sorted(nodes, key=lambda n: int(n.device.removeprefix("/dev/video")))


def find_video_node(usb_id: str, sysfs_root: str | Path = "/sys") -> str:
    """The capture node (``/dev/videoN``) of the USB device ``usb_id`` now; SourceError if none."""
    vendor, product = parse_usb_id(usb_id)
    want = f"{vendor:04x}:{product:04x}"
    matches = [n for n in list_video_nodes(sysfs_root) if n.usb_id == want]
    if not matches:
        raise SourceError(f"USB grabber {want}: no video node found (not plugged in?)")
    matches.sort(key=lambda n: (n.index, int(n.device.removeprefix("/dev/video"))))
    return matches[0].device


def find_usb_device(usb_id: str):  # -> usb.core.Device
    """The pyusb device for ``usb_id``; SourceError when absent or pyusb has no backend."""
    import usb.core

    vendor, product = parse_usb_id(usb_id)
    try:
        dev = usb.core.find(idVendor=vendor, idProduct=product)
    except usb.core.NoBackendError:
        raise SourceError(
            f"USB {vendor:04x}:{product:04x}: pyusb found no libusb backend (install libusb-1.0)"
        ) from None
    except usb.core.USBError as err:
        raise SourceError(f"USB {vendor:04x}:{product:04x}: look-up failed: {err}") from None
    if dev is None:
        raise SourceError(f"USB {vendor:04x}:{product:04x}: no such device on any USB bus")
    return dev


def reset_device(usb_id: str) -> None:
    """USB port reset of the grabber (it re-enumerates); SourceError with the reason on failure."""
    import usb.core
    import usb.util

    dev = find_usb_device(usb_id)
    where = f"bus {getattr(dev, 'bus', '?')} address {getattr(dev, 'address', '?')}"
    try:
        dev.reset()
    except usb.core.USBError as err:
        hint = " (the service needs write access to /dev/bus/usb: udev rule)" if err.errno == 13 \
            else ""
        raise SourceError(f"USB {usb_id} ({where}): reset failed: {err}{hint}") from None
    finally:
        usb.util.dispose_resources(dev)
    log.warning("USB %s (%s): reset", usb_id, where)
