"""Helpers shared by the Modbus and serial tests (no tests here).

- ``truth_fv(seq)``: a FeatureVector from a ground-truth-like scripted motion, every value a known
  function of ``seq`` and the target slot, so a reader can check that what it read is exactly one
  frame (``expected_values``).
- ``pty_pair``: a real socat pseudo-terminal pair (the two ends of a null-modem cable).
- ``running_modbus``: a ModbusOutput on a free loopback port.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from conftest import wait_until

from daemon.commands import CommandQueue
from daemon.drivers.modbus import ModbusConfig, ModbusOutput
from daemon.features import (
    FEATURE_FIELDS,
    FeatureVector,
    StatusFlags,
    TargetFeatures,
    TargetStatus,
)

IDENTITY = {
    "product": "sonotrack",
    "version": "0.1.0",
    "config_checksum": 0x1234ABCD,
    "map_version": 1,
    "profiles": ["deep", "default", "shallow"],
}

VALID_FLAGS = (
    StatusFlags.RUNNING
    | StatusFlags.SOURCE_OK
    | StatusFlags.TARGET_ACQUIRED
    | StatusFlags.FEATURES_VALID
    | StatusFlags.CALIBRATION_LOADED
)

need_socat = pytest.mark.skipif(shutil.which("socat") is None, reason="socat not installed")
need_mbpoll = pytest.mark.skipif(shutil.which("mbpoll") is None, reason="mbpoll not installed")


def truth_target(seq: int, slot: int, valid: bool = True) -> TargetFeatures:
    """Target ``slot`` at frame ``seq``: an ellipse swinging laterally (the phantom's 'lateral')."""
    phase = 2.0 * math.pi * (seq % 100) / 100.0
    a_px, b_px = 30.0 + slot, 20.0 + 0.01 * (seq % 100)
    cx_px = 320.0 + 80.0 * math.sin(phase) + 100.0 * slot
    cy_px = 240.0 + 10.0 * slot + 0.001 * seq
    theta = 10.0 * math.sin(phase)
    s = 0.1  # mm / px
    return TargetFeatures(
        target_id=slot,
        status=TargetStatus.TRACKING if valid else TargetStatus.LOST,
        valid=valid,
        area_px=math.pi * a_px * b_px,
        cx_px=cx_px,
        cy_px=cy_px,
        theta_deg=theta,
        semi_major_px=a_px,
        semi_minor_px=b_px,
        eccentricity=math.sqrt(1.0 - (b_px / a_px) ** 2),
        area_mm2=math.pi * a_px * b_px * s * s,
        cx_mm=cx_px * s,
        cy_mm=cy_px * s,
        theta_mm_deg=theta,
        semi_major_mm=a_px * s,
        semi_minor_mm=b_px * s,
        iterations=5 + (seq % 7),
        stop="converged",
    )


def truth_fv(
    seq: int,
    n_targets: int = 4,
    valid: bool = True,
    invalid_slots: tuple[int, ...] = (),
    desired: dict[int, dict[str, float]] | None = None,
    heartbeat: int | None = None,
) -> FeatureVector:
    flags = VALID_FLAGS if valid else (VALID_FLAGS & ~StatusFlags.FEATURES_VALID)
    now = time.monotonic()
    return FeatureVector(
        seq=seq,
        heartbeat=seq if heartbeat is None else heartbeat,
        t_capture_s=now - 0.01,
        t_publish_s=now,
        wall_time_s=time.time(),
        flags=StatusFlags(flags),
        proc_ms=4.0 + 0.001 * (seq % 1000),
        latency_ms=9.0 + 0.001 * (seq % 1000),
        dropped_frames=seq // 10,
        deadline_misses=seq // 20,
        profile="default",
        targets=tuple(truth_target(seq, n, n not in invalid_slots) for n in range(n_targets)),
        desired=desired or {},
    )


def expected_values(seq: int, slot: int) -> tuple[float, ...]:
    """What a reader must see for target ``slot`` of frame ``seq`` (as float32)."""
    import struct

    vals = truth_target(seq, slot).values()
    return tuple(struct.unpack(">f", struct.pack(">f", v))[0] for v in vals)


assert len(FEATURE_FIELDS) == 13


@contextmanager
def pty_pair(tmp_path: Path, name: str = "tty") -> Iterator[tuple[str, str, subprocess.Popen]]:
    """Two linked pseudo-terminals from socat (raw, no echo); yields (end_a, end_b, process)."""
    a, b = tmp_path / f"{name}A", tmp_path / f"{name}B"
    proc = start_socat(a, b)
    try:
        yield str(a), str(b), proc
    finally:
        stop_socat(proc)


def start_socat(a: Path, b: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        ["socat", "-d", "-d", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 5.0
    while not (a.exists() and b.exists()):
        if time.monotonic() > deadline or proc.poll() is not None:
            stop_socat(proc)
            raise RuntimeError("socat did not create the pty pair")
        time.sleep(0.01)
    return proc


def stop_socat(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextmanager
def running_modbus(
    overrides: dict[str, Any] | None = None,
    identity: dict[str, Any] | None = None,
    queue: CommandQueue | None = None,
) -> Iterator[tuple[ModbusOutput, CommandQueue]]:
    """A started ModbusOutput on 127.0.0.1:<free port> (modbus.tcp.port = 0)."""
    data: dict[str, Any] = {"tcp": {"port": 0}}
    for k, v in (overrides or {}).items():
        if isinstance(v, dict) and isinstance(data.get(k), dict):
            data[k] = {**data[k], **v}
        else:
            data[k] = v
    cfg = ModbusConfig.model_validate(data)
    out = ModbusOutput(cfg, identity or IDENTITY)
    q = queue or CommandQueue()
    out.start(q)
    try:
        yield out, q
    finally:
        out.stop()


def publish_and_wait(out: ModbusOutput, fv: FeatureVector, timeout_s: float = 10.0) -> None:
    """Publish and wait until the server thread has written it (frames_written moves)."""
    before = out.frames_written
    out.publish(fv)
    wait_until(lambda: out.frames_written != before, timeout_s, 0.002,
               "the server to write the published frame")
