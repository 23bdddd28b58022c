"""Serial feature stream: telegram format (and the worked example in docs/serial.md), then the
real thing through a socat pty pair read by pyserial: every telegram, CRC, no gap; drops when
the port cannot keep up; the adapter disappearing and coming back."""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import pytest
import serial
from conftest import wait_until
from test_modbus_peers import expected_values, need_socat, start_socat, stop_socat, truth_fv

from daemon.drivers.serial import (
    SerialOutput,
    SerialStreamConfig,
    TelegramError,
    crc16,
    decode_ascii,
    decode_binary,
    encode_ascii,
    encode_binary,
    read_binary,
    telegram_from,
)
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.servo import ServoCommand

ROOT = Path(__file__).resolve().parent.parent


def worked_example() -> FeatureVector:
    t = TargetFeatures(0, TargetStatus.TRACKING, True, area_px=1884.956, cx_px=322.5,
                       cy_px=241.25, theta_deg=12.5, semi_major_px=30.0, semi_minor_px=20.0,
                       eccentricity=0.745356, area_mm2=18.84956, cx_mm=32.25, cy_mm=24.125,
                       theta_mm_deg=12.5, semi_major_mm=3.0, semi_minor_mm=2.0, iterations=7)
    servo = ServoCommand(valid=True, vx_mm_s=0.25, vy_mm_s=0.125, wz_deg_s=-1.5, t_s=0.0,
                         t_expiry_s=0.12, active=True)
    return FeatureVector(seq=1000, heartbeat=1000, t_capture_s=0.0, t_publish_s=0.0,
                         wall_time_s=0.0, flags=StatusFlags(0x108F), proc_ms=4.25,
                         latency_ms=9.5, targets=(t,), desired={0: {"cx_mm": 32.0, "cy_mm": 24.0}},
                         servo=servo)


def test_crc_is_ccitt_false() -> None:
    assert crc16(b"123456789") == 0x29B1


def test_docs_worked_example_is_what_is_sent() -> None:
    doc = (ROOT / "docs" / "serial.md").read_text()
    tg = telegram_from(worked_example())
    assert encode_binary(tg).hex(" ") in doc
    assert encode_ascii(tg).decode().rstrip("\r\n") in doc
    # the per-field dump adds up to the same bytes
    dump = doc.split("Binary, 109 bytes:")[1].split("```text")[1].split("```")[0]
    hexes = "".join(re.match(r"^((?:[0-9a-f]{2} )+)", ln + " ").group(1)
                    for ln in dump.strip().splitlines())
    assert bytes.fromhex(hexes) == encode_binary(tg)


def test_binary_and_ascii_round_trip() -> None:
    fv = truth_fv(77, desired={1: {"cx_mm": 40.0}})
    tg = telegram_from(fv)
    b = decode_binary(encode_binary(tg))
    assert (b.seq, b.heartbeat, b.flags) == (77, 77, int(fv.flags))
    for n, rec in enumerate(b.targets):
        assert rec.target_id == n and rec.flags & 1
        assert rec.values == expected_values(77, n)
    assert b.targets[1].flags & 2 and b.targets[1].errors[1] == pytest.approx(
        fv.targets[1].cx_mm - 40.0, abs=1e-4)
    a = decode_ascii(encode_ascii(tg))
    assert a.seq == 77 and len(a.targets) == 4
    assert a.targets[2].values == pytest.approx(expected_values(77, 2), abs=5e-4)


def test_invalid_frame_telegram_has_zeros_and_no_valid_bit() -> None:
    tg = decode_binary(encode_binary(telegram_from(truth_fv(3, valid=False))))
    assert all(r.flags & 1 == 0 and set(r.values) == {0.0} for r in tg.targets)
    assert not tg.flags & StatusFlags.FEATURES_VALID


def test_corruption_is_detected() -> None:
    b = bytearray(encode_binary(telegram_from(truth_fv(5))))
    b[30] ^= 0x01
    with pytest.raises(TelegramError, match="CRC"):
        decode_binary(bytes(b))
    line = encode_ascii(telegram_from(truth_fv(5))).replace(b",5,", b",6,", 1)
    with pytest.raises(TelegramError, match="checksum"):
        decode_ascii(line)


def test_reader_resyncs_after_garbage_and_a_truncated_telegram() -> None:
    t1 = encode_binary(telegram_from(truth_fv(1)))
    t2 = encode_binary(telegram_from(truth_fv(2)))
    t3 = encode_binary(telegram_from(truth_fv(3)))
    buf = bytearray(b"\x00\x17\xa5" + t1[:10] + t2 + t3[:-3])
    good, bad = read_binary(buf)
    assert [t.seq for t in good] == [2] and bad >= 1  # t2 survives the truncated t1
    buf += t3[-3:]
    good, bad = read_binary(buf)
    assert [t.seq for t in good] == [3] and bad == 0 and not buf


class Reader:
    """The far end of the cable: pyserial, decoding every telegram."""

    def __init__(self, path: str, fmt: str) -> None:
        self.port = serial.Serial(path, 115200, timeout=0.002)
        self.fmt = fmt
        self.buf = bytearray()
        self.seqs: list[int] = []
        self.bad = 0
        self.telegrams = []

    def poll(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.buf += self.port.read(4096)
            if self.fmt == "binary":
                good, bad = read_binary(self.buf)
                self.bad += bad
            else:
                good = []
                while b"\n" in self.buf:
                    i = self.buf.index(b"\n")
                    line = bytes(self.buf[: i + 1])
                    del self.buf[: i + 1]
                    try:
                        good.append(decode_ascii(line))
                    except TelegramError:
                        self.bad += 1
            self.telegrams += good
            self.seqs += [t.seq for t in good]

    def poll_until(self, done, timeout_s: float = 20.0, what: str = "telegrams") -> None:
        """Read until ``done()`` (not for a fixed time: a loaded machine delivers later)."""
        wait_until(lambda: (self.poll(0.02), done())[1], timeout_s, 0.0, what)

    def close(self) -> None:
        self.port.close()


def _cfg(port: str, fmt: str = "binary", **kw) -> SerialStreamConfig:
    return SerialStreamConfig(enabled=True, port=port, format=fmt, reopen_interval_s=0.1, **kw)


@need_socat
@pytest.mark.parametrize("fmt", ["binary", "ascii"])
def test_every_telegram_arrives_with_good_crc_and_no_gap(tmp_path, fmt) -> None:
    a, b = tmp_path / "ttyA", tmp_path / "ttyB"
    proc = start_socat(a, b)
    reader = Reader(str(b), fmt)
    out = SerialOutput(_cfg(str(a), fmt))
    try:
        out.start()
        for seq in range(1, 201):  # 200 frames at 100 Hz (4x the loop rate)
            out.publish(truth_fv(seq))
            reader.poll(0.01)
        reader.poll_until(lambda: len(reader.seqs) >= 200 or out.stats()["dropped"], 30.0)
        reader.poll(0.05)  # and nothing more after the last one
    finally:
        out.stop()
        reader.close()
        stop_socat(proc)
    assert reader.bad == 0
    assert reader.seqs == list(range(1, 201)), "gap or reorder in the stream"
    assert out.stats()["dropped"] == 0 and out.stats()["sent"] == 200
    last = reader.telegrams[-1]
    tol = 0.0 if fmt == "binary" else 5e-4
    assert last.targets[3].values == pytest.approx(expected_values(200, 3), abs=tol)


@need_socat
def test_a_port_that_cannot_keep_up_drops_and_counts(tmp_path) -> None:
    a, b = tmp_path / "ttyA", tmp_path / "ttyB"
    proc = start_socat(a, b)
    out = SerialOutput(_cfg(str(a), queue_size=4, write_timeout_s=0.05))
    try:
        out.start()
        n = 3000  # about 1 MB, nobody reading: the pty fills up
        t0 = time.monotonic()
        for seq in range(1, n + 1):
            out.publish(truth_fv(seq))
        publish_s = time.monotonic() - t0
        # the writer settles: every telegram sent, dropped or still queued
        wait_until(lambda: (s := out.stats())["sent"] + s["dropped"] + s["queued"] == n, 20.0)
        st = out.stats()
        assert st["dropped"] > 0
        assert st["sent"] + st["dropped"] + st["queued"] == n  # every telegram accounted for
        assert publish_s < 10.0  # publish returned; it never waited for the port
        # a reader arriving later gets intact telegrams again
        reader = Reader(str(b), "binary")
        try:
            reader.poll(0.3)
            for seq in range(n + 1, n + 21):
                out.publish(truth_fv(seq))
                reader.poll(0.02)
            reader.poll_until(lambda: n + 20 in reader.seqs, 30.0, f"telegram {n + 20}")
        finally:
            reader.close()
        assert n + 20 in reader.seqs
        assert reader.seqs == sorted(reader.seqs)
    finally:
        out.stop()
        stop_socat(proc)


def _publish_until(out, seq: list[int], pause, done, what: str, timeout_s: float = 20.0) -> None:
    """Publish frames ``seq[0] + 1``, ... (``pause()`` after each) until ``done()``."""

    def step():
        seq[0] += 1
        out.publish(truth_fv(seq[0]))
        pause()
        return done()

    wait_until(step, timeout_s, 0.0, what)


@need_socat
def test_adapter_that_disappears_is_reopened_when_it_returns(tmp_path) -> None:
    a, b = tmp_path / "ttyA", tmp_path / "ttyB"
    out = SerialOutput(_cfg(str(a)))
    out.start()  # the adapter is not plugged in yet: no error, telegrams dropped
    try:
        for seq in range(1, 6):
            out.publish(truth_fv(seq))
            time.sleep(0.02)
        assert not out.stats()["connected"]
        proc = start_socat(a, b)  # plugged in
        reader = Reader(str(b), "binary")
        seq = [100]  # the last published
        _publish_until(out, seq, lambda: reader.poll(0.05), lambda: reader.seqs,
                       "telegrams after the adapter appeared")
        assert reader.seqs, "never reopened after the adapter appeared"
        # the writer process's counters reach this side after its telegrams may: waited for
        wait_until(lambda: out.stats()["opens"] >= 1, 10.0, 0.01, "the open counted")
        assert out.stats()["opens"] == 1
        reader.close()
        stop_socat(proc)  # pulled out
        _publish_until(out, seq, lambda: time.sleep(0.02), lambda: not out.stats()["connected"],
                       "the lost port to be noticed")
        assert not out.stats()["connected"], "the lost port was not noticed"
        dropped = out.stats()["dropped"]
        proc = start_socat(a, b)  # plugged in again
        reader = Reader(str(b), "binary")
        first_after = seq[0] + 1
        _publish_until(out, seq, lambda: reader.poll(0.05), lambda: reader.seqs,
                       "telegrams after the adapter came back")
        reader.close()
        stop_socat(proc)
        assert reader.seqs and min(reader.seqs) >= first_after
        assert out.stats()["opens"] == 2 and out.stats()["dropped"] >= dropped
    finally:
        out.stop()


@need_socat
def test_a_stopped_writer_process_never_blocks_publish(tmp_path) -> None:
    """The writer is a child process: frozen (SIGSTOP), its pipe fills, and ``publish`` still
    returns at once (the daemon's queue drops and counts); thawed, it streams again."""
    a, b = tmp_path / "ttyA", tmp_path / "ttyB"
    proc = start_socat(a, b)
    reader = Reader(str(b), "binary")
    out = SerialOutput(_cfg(str(a), queue_size=4))
    seq = [0]
    try:
        out.start()
        _publish_until(out, seq, lambda: reader.poll(0.02), lambda: reader.seqs,
                       "telegrams before the freeze")
        pid = out.writer_pid
        assert pid is not None and pid != os.getpid()
        os.kill(pid, signal.SIGSTOP)
        try:
            n = 3000  # far more than the pipe holds
            t0 = time.monotonic()
            for _ in range(n):
                seq[0] += 1
                out.publish(truth_fv(seq[0]))
            publish_s = time.monotonic() - t0
            frozen = out.stats()
        finally:
            os.kill(pid, signal.SIGCONT)
        assert frozen["dropped"] > 0, frozen  # the daemon's own queue dropped, counted
        assert publish_s < 10.0  # publish returned; it never waited for the frozen writer
        _publish_until(out, seq, lambda: reader.poll(0.02), lambda: seq[0] in reader.seqs,
                       "telegrams after the freeze")
        assert reader.seqs == sorted(reader.seqs)
        total = seq[0]
        wait_until(lambda: (s := out.stats())["sent"] + s["dropped"] + s["queued"] == total,
                   20.0, what="every telegram accounted for")
    finally:
        out.stop()
        reader.close()
        stop_socat(proc)
    assert reader.bad == 0
