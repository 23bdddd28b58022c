"""The emulated grabber for tests and benches: build ``v4l2emu.c``, feed it frames, drive faults.

``EmulatedGrabber(workdir, frames)`` writes the frames (uint8, shape (n, h, w)) as the raw file
the library serves, and gives the environment (``env``) that makes a child process see the
device ``device`` through ``LD_PRELOAD``. ``unplug``/``replug``/``stall``/``corrupt``/``cut``
write the control file (atomically); ``events`` reads the library's event log (open, formats
asked and given, every frame produced with its timestamp and source frame). ``min_buffers``:
the fewest buffers the "driver" grants (1: as many as asked, like uvcvideo; vb2 drivers often
insist on 2 to 4).

The library is built once per source text with the system compiler into the temp directory
(``library()``; None without a compiler: the tests skip, ``.ci/run`` installs gcc).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import struct
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SOURCE = Path(__file__).with_name("v4l2emu.c")
#: a node number no machine of ours has; the library answers for this path only
DEVICE = "/dev/video42"


def library() -> Path | None:
    """The built ``libv4l2emu.so`` (built on first use, cached by the source's hash)."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:16]
    out = Path(tempfile.gettempdir()) / f"libv4l2emu-{digest}-{os.getuid()}.so"
    if out.exists():
        return out
    tmp = out.with_suffix(f".{os.getpid()}.tmp")
    subprocess.run([cc, "-O2", "-Wall", "-shared", "-fPIC", "-o", str(tmp), str(SOURCE),
                    "-ldl", "-lpthread"], check=True, capture_output=True, timeout=120)
    tmp.replace(out)  # atomic: parallel builders agree
    return out


def sysfs_tree(root: Path, node: str = "video42") -> Path:
    """A sysfs-shaped tree under ``root``: the grabber (USB 1b71:3002, usbtv) as ``node``;
    called again with another node after ``unplug_node``, it comes back under that number."""
    intf = root / "devices" / "pci0000:00" / "0000:00:14.0" / "usb1" / "1-2" / "1-2:1.0"
    if not intf.is_dir():
        intf.mkdir(parents=True)
        (intf.parent / "idVendor").write_text("1b71\n")
        (intf.parent / "idProduct").write_text("3002\n")
    cls = root / "class" / "video4linux" / node
    cls.mkdir(parents=True)
    (cls / "name").write_text("usbtv\n")
    (cls / "index").write_text("0\n")
    (cls / "device").symlink_to(intf)
    return root


def unplug_node(root: Path, node: str = "video42") -> None:
    """What udev does when the grabber goes: its class entry disappears."""
    shutil.rmtree(root / "class" / "video4linux" / node)


@dataclass
class Event:
    kind: str
    fields: dict[str, str]


class EmulatedGrabber:
    """One emulated device: its frames, control file and event log under ``workdir``."""

    def __init__(self, workdir: Path, frames: np.ndarray, *, device: str = DEVICE,
                 sizes: str | None = None, formats: str | None = None,
                 mjpeg: list[bytes] | None = None, min_buffers: int = 1,
                 driver: str = "usbtv", card: str = "usbtv", aliases: tuple[str, ...] = (),
                 realtime_stamps: bool = False) -> None:
        lib = library()
        if lib is None:
            raise RuntimeError("no C compiler (gcc) to build the emulated V4L2 device")
        workdir.mkdir(parents=True, exist_ok=True)
        self.device = device
        self.frames = np.ascontiguousarray(frames, dtype=np.uint8)
        self.raw = workdir / "frames.raw"
        self.frames.tofile(self.raw)
        self.control_path = workdir / "control"
        self.log_path = workdir / "events.log"
        self.control_path.write_text("")
        self._id = 0
        _, h, w = self.frames.shape
        self.env: dict[str, str] = {
            "LD_PRELOAD": str(lib), "V4L2EMU_DEVICE": ":".join((device, *aliases)),
            "V4L2EMU_FRAMES": str(self.raw),
            "V4L2EMU_FRAMES_SIZE": f"{w}x{h}", "V4L2EMU_CONTROL": str(self.control_path),
            "V4L2EMU_LOG": str(self.log_path), "V4L2EMU_MIN_BUFFERS": str(min_buffers),
            "V4L2EMU_DRIVER": driver, "V4L2EMU_CARD": card,
        }
        if sizes:
            self.env["V4L2EMU_SIZES"] = sizes
        if realtime_stamps:
            self.env["V4L2EMU_CLOCK"] = "realtime"
        if formats:
            self.env["V4L2EMU_FORMATS"] = formats
        if mjpeg:
            path = workdir / "frames.mjpeg"
            path.write_bytes(b"".join(struct.pack("<I", len(j)) + j for j in mjpeg))
            self.env["V4L2EMU_MJPEG"] = str(path)
        self._state: dict[str, int] = {}

    # ------------------------------------------------------------------ faults
    def _write(self, **oneshot: int) -> None:
        self._id += 1
        lines = [f"id={self._id}"] + [f"{k}={v}" for k, v in {**self._state, **oneshot}.items()]
        tmp = self.control_path.with_suffix(".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(self.control_path)

    def unplug(self) -> None:
        self._state["unplugged"] = 1
        self._write()

    def replug(self) -> None:
        self._state["unplugged"] = 0
        self._write()

    def stall(self, ms: int) -> None:
        self._write(stall_ms=ms)

    def corrupt(self, n: int) -> None:
        self._write(corrupt=n)

    def cut(self, n: int) -> None:
        """``n`` buffers half filled (bytesused half the image)."""
        self._write(short=n)

    # ------------------------------------------------------------------ what it did
    def events(self, kind: str | None = None) -> list[Event]:
        try:
            text = self.log_path.read_text()
        except FileNotFoundError:
            return []
        out = []
        for line in text.splitlines():
            head, *rest = line.split(" ")
            if kind is not None and head != kind:
                continue
            out.append(Event(head, dict(p.split("=", 1) if "=" in p else (p, "1")
                                        for p in rest)))
        return out

    def lines(self, prefix: str) -> list[str]:
        try:
            return [ln for ln in self.log_path.read_text().splitlines() if ln.startswith(prefix)]
        except FileNotFoundError:
            return []

    def produced(self) -> dict[int, Event]:
        """Buffer timestamp (µs) -> the emulator's ``frame`` event (src, seq, corrupt, short)."""
        return {int(e.fields["ts_us"]): e for e in self.events("frame")}

    def source_of(self) -> dict[int, int]:
        """Buffer timestamp (µs) -> source frame index, for every frame produced."""
        return {int(e.fields["ts_us"]): int(e.fields["src"]) for e in self.events("frame")}
