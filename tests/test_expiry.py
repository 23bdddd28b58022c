"""Every published value carries its expiry, and each output enforces it on its own clock.

The rule (``FeatureVector.t_expiry_s``, ``as_expired``), then the Modbus server in its real
child process read by pymodbus's client: VALID up to the expiry and never after it (at a read,
and on the server's own timer with no read at all), SOURCE_OK cleared, DATA_STALE set, zeros;
``data_age_ms`` is the age at the read, between the client's own bounds. The serial stream
through a socat pty pair: a not-valid telegram at the expiry when no successor comes, never a
valid one past it.
"""

from __future__ import annotations

import dataclasses
import json
import time
import urllib.request

import pytest
import serial
from conftest import wait_until
from expiry_support import Poller, assert_age_register_is_the_age_at_the_read
from http_support import make_frame, make_fv, truth_targets
from test_modbus_peers import (
    need_socat,
    pty_pair,
    publish_and_wait,
    running_modbus,
    truth_fv,
)

from daemon import registers as rm
from daemon.commands import CommandQueue
from daemon.drivers.http import HttpConfig, StatusServer
from daemon.drivers.serial import SerialOutput, SerialStreamConfig, Telegram, read_binary
from daemon.features import FEATURE_FIELDS, FeatureVector, StatusFlags

#: the Modbus server's and the serial writer's child processes, socat pty pairs, real sockets
pytestmark = pytest.mark.integration

VALID = StatusFlags.FEATURES_VALID


def expiring_fv(seq: int, life_s: float, age_s: float = 0.0) -> FeatureVector:
    """A valid vector captured ``age_s`` ago that expires ``life_s`` after its capture."""
    fv = truth_fv(seq)
    t_capture_s = time.monotonic() - age_s
    return dataclasses.replace(fv, t_capture_s=t_capture_s, t_expiry_s=t_capture_s + life_s)


# --------------------------------------------------------------------------- the rule
def test_as_expired_takes_back_every_promise_and_keeps_the_rest() -> None:
    fv = expiring_fv(7, 0.12)
    assert fv.valid and fv.flags & StatusFlags.SOURCE_OK
    assert not fv.expired(fv.t_capture_s + 0.119) and fv.expired(fv.t_capture_s + 0.12)
    assert fv.live(fv.t_capture_s + 0.05) is fv
    e = fv.live(fv.t_capture_s + 0.2)
    assert not e.valid and not e.flags & StatusFlags.SOURCE_OK
    assert e.flags & StatusFlags.DATA_STALE and e.flags & StatusFlags.RUNNING
    assert not any(t.valid for t in e.targets) and {t.reason for t in e.targets} == {"expired"}
    assert (e.seq, e.heartbeat, e.t_capture_s) == (fv.seq, fv.heartbeat, fv.t_capture_s)
    # a vector without an expiry (built outside the loop) never expires; its JSON says null
    assert not truth_fv(1).expired(1e12) and truth_fv(1).to_json_dict()["t_expiry_s"] is None
    assert fv.to_json_dict()["t_expiry_s"] == fv.t_expiry_s


def test_data_age_register_saturates_and_says_no_data() -> None:
    fv = expiring_fv(1, 0.12)
    assert rm.data_age_ms(fv, fv.t_capture_s + 0.0421) == 42
    assert rm.data_age_ms(fv, fv.t_capture_s + 70.0) == rm.AGE_SATURATED_MS
    assert rm.data_age_ms(fv, fv.t_capture_s - 1.0) == 0  # clocks never run back; clamp anyway
    assert rm.data_age_ms(None, 5.0) == rm.AGE_SATURATED_MS
    f = rm.BY_NAME["data_age_ms"]
    assert f.table == rm.Table.INPUT and rm.STATUS_BASE <= f.address < rm.TARGET_BASE


# --------------------------------------------------------------------------- Modbus server
def test_modbus_serves_valid_until_the_expiry_and_never_after() -> None:
    life_s = 0.15
    with running_modbus({"stale_after_s": 5.0}) as (out, _q):
        poller = Poller(out.tcp_address[1])
        poller.start()
        try:
            publish_and_wait(out, expiring_fv(3, 60.0))
            first = poller.wait_for(lambda r: r.valid, 5.0, "a VALID read")
            fv = expiring_fv(4, life_s)  # the next frame, then nothing more
            publish_and_wait(out, fv)
            gone = poller.wait_for(lambda r: not r.valid, 5.0, "VALID to go down")
        finally:
            poller.stop()
    reads = poller.reads
    valid = [r for r in reads if r.valid]
    assert first.t0_cx_px != 0.0 and first.flags & StatusFlags.SOURCE_OK
    # no read sent at or after the expiry returned VALID
    assert all(r.t_sent_s < fv.t_expiry_s for r in valid), "VALID served past the expiry"
    # ... and VALID went down at the expiry, not at the publisher timeout (5 s, which would
    # clear RUNNING too)
    assert fv.t_expiry_s - 0.005 <= gone.t_answered_s
    assert gone.flags & StatusFlags.DATA_STALE and gone.flags & StatusFlags.RUNNING
    assert not gone.flags & StatusFlags.SOURCE_OK
    assert gone.t0_flags & rm.TARGET_FLAG_VALID == 0 and gone.t0_cx_px == 0.0
    # the age register is the age at the read: between the client's own two bounds
    assert_age_register_is_the_age_at_the_read(reads)
    assert all(r.age_reg_ms < life_s * 1e3 for r in valid if r.expiry_ms == life_s * 1e3)


def test_modbus_expires_on_its_own_timer_without_any_read() -> None:
    with running_modbus({"stale_after_s": 5.0}) as (out, _q):
        fv = expiring_fv(4, 0.1)
        publish_and_wait(out, fv)
        deadline = time.monotonic() + 5.0
        while out.stats().get("expired_blocks", 0) < 1:  # the server's stats, sent by itself
            assert time.monotonic() < deadline, "the server never expired the block by itself"
            time.sleep(0.005)
        assert time.monotonic() >= fv.t_expiry_s
        poller = Poller(out.tcp_address[1])
        poller.start()
        try:
            r = poller.wait_for(lambda r: True, 5.0, "a read")
        finally:
            poller.stop()
    assert not r.valid and r.flags & StatusFlags.DATA_STALE and r.t0_cx_px == 0.0
    assert out.stats()["expired_blocks"] == 1  # once, not at every read


def test_modbus_writes_a_vector_that_arrives_expired_as_not_valid() -> None:
    with running_modbus({"stale_after_s": 5.0}) as (out, _q):
        poller = Poller(out.tcp_address[1])
        poller.start()
        try:
            publish_and_wait(out, expiring_fv(5, 0.12, age_s=0.2))
            r = poller.wait_for(lambda r: r.capture_ms != 0, 5.0, "the frame")
            # a fresh one is valid again at once
            publish_and_wait(out, expiring_fv(6, 5.0))
            back = poller.wait_for(lambda r: r.valid, 5.0, "VALID again")
        finally:
            poller.stop()
    assert not r.valid and r.flags & StatusFlags.DATA_STALE and r.t0_cx_px == 0.0
    assert r.age_reg_ms >= 200
    assert back.t0_cx_px != 0.0 and back.flags & StatusFlags.SOURCE_OK


@pytest.mark.parametrize("holding", [False, True])
def test_the_holding_mirror_expires_and_ages_alike(holding: bool) -> None:
    with running_modbus({"stale_after_s": 5.0}) as (out, _q):
        from pymodbus.client import ModbusTcpClient

        c = ModbusTcpClient("127.0.0.1", port=out.tcp_address[1], timeout=2, retries=0)
        assert c.connect()
        read = c.read_holding_registers if holding else c.read_input_registers
        try:
            fv = expiring_fv(8, 0.1)
            publish_and_wait(out, fv)
            deadline = time.monotonic() + 5.0
            while True:
                t_sent = time.monotonic()
                r = read(rm.STATUS_BASE, count=64)
                d = rm.decode_block(r.registers, rm.STATUS_BASE)
                if t_sent >= fv.t_expiry_s:
                    break
                assert time.monotonic() < deadline
                time.sleep(0.005)
        finally:
            c.close()
    assert not d["status_flags"] & VALID and d["t0_flags"] & 1 == 0
    assert all(d[f"t0_{f}"] == 0.0 for f in FEATURE_FIELDS)
    assert d["data_age_ms"] >= 100 and d["expiry_ms"] == 100


# --------------------------------------------------------------------------- serial stream
class _Telegrams:
    """The far end of a socat pty pair: every binary telegram with the time it was read."""

    def __init__(self, path: str) -> None:
        self.port = serial.Serial(path, 115200, timeout=0.002)
        self.buf = bytearray()
        self.got: list[tuple[float, Telegram]] = []

    def until(self, pred, timeout_s: float, what: str) -> tuple[float, Telegram]:
        deadline = time.monotonic() + timeout_s
        seen = len(self.got)
        while True:
            for item in self.got[seen:]:
                if pred(item[1]):
                    return item
            seen = len(self.got)
            assert time.monotonic() < deadline, f"timed out waiting for {what}: {self.got[-3:]}"
            self.buf += self.port.read(4096)
            good, bad = read_binary(self.buf)
            assert bad == 0
            t_s = time.monotonic()
            self.got += [(t_s, tg) for tg in good]

    def close(self) -> None:
        self.port.close()


def _valid_telegram(tg: Telegram) -> bool:
    return bool(tg.flags & VALID) or any(r.flags & 1 for r in tg.targets)


@need_socat
def test_serial_sends_a_not_valid_telegram_when_the_newest_expires(tmp_path) -> None:
    """The loop publishes one vector and then nothing (stalled): the writer thread, on its own
    clock, sends it once more at its expiry, not valid; nothing valid after the expiry."""
    with pty_pair(tmp_path) as (a, b, _socat):
        far = _Telegrams(b)
        out = SerialOutput(SerialStreamConfig(enabled=True, port=a, reopen_interval_s=0.1))
        try:
            out.start()
            fv = expiring_fv(11, 1.0)
            out.publish(fv)
            _t, first = far.until(lambda tg: True, 5.0, "the telegram")
            t_expired, again = far.until(lambda tg: True, 5.0, "the expiry telegram")
            # the writer counts a telegram after writing it: the far end may see it first
            stats = wait_until(lambda: (s := out.stats())["sent"] >= 2 and s, 5.0,
                               what="the expiry telegram counted")
        finally:
            out.stop()
            far.close()
    assert _valid_telegram(first) and first.seq == 11
    assert t_expired >= fv.t_expiry_s, "the expiry telegram came before the expiry"
    assert (again.seq, again.heartbeat) == (first.seq, first.heartbeat)  # nothing new
    assert not _valid_telegram(again)
    assert again.flags & StatusFlags.DATA_STALE and not again.flags & StatusFlags.SOURCE_OK
    assert again.flags & StatusFlags.RUNNING  # the loop said running; only the data expired
    assert all(v == 0.0 for r in again.targets for v in (*r.values, *r.errors))
    assert stats["expired"] == 1 and stats["sent"] == 2  # once, not again and again


@need_socat
def test_serial_never_sends_valid_past_the_expiry(tmp_path) -> None:
    """A vector already expired when the writer takes it goes out not valid; a fresh one right
    after is valid again, with no extra expiry telegram in between."""
    with pty_pair(tmp_path) as (a, b, _socat):
        far = _Telegrams(b)
        out = SerialOutput(SerialStreamConfig(enabled=True, port=a, reopen_interval_s=0.1))
        try:
            out.start()
            out.publish(expiring_fv(21, 0.12, age_s=0.3))
            _t, late = far.until(lambda tg: tg.seq == 21, 5.0, "the late telegram")
            out.publish(expiring_fv(22, 10.0))
            _t, fresh = far.until(lambda tg: tg.seq == 22, 5.0, "the fresh telegram")
        finally:
            out.stop()
            far.close()
    assert not _valid_telegram(late) and late.flags & StatusFlags.DATA_STALE
    assert _valid_telegram(fresh) and fresh.targets[0].values[1] != 0.0
    assert [tg.seq for _t, tg in far.got] == [21, 22]


# --------------------------------------------------------------------------- status page, API
def _get_json(url: str) -> tuple[float, dict]:
    """(time the request went out, the JSON answer)."""
    t_sent = time.monotonic()
    with urllib.request.urlopen(url, timeout=5) as r:
        return t_sent, json.loads(r.read())


def test_api_and_page_say_stale_past_the_expiry_computed_at_the_request() -> None:
    srv = StatusServer(HttpConfig(port=0))
    srv.start(CommandQueue())
    frame = make_frame(40)
    try:
        fv = dataclasses.replace(make_fv(40, truth_targets(0)), t_capture_s=time.monotonic())
        srv.publish_frame(frame, dataclasses.replace(fv, t_expiry_s=fv.t_capture_s + 60.0))
        _t, before = _get_json(srv.url + "api/features")
        jpeg_valid = urllib.request.urlopen(srv.url + "frame.jpg", timeout=5).read()
        # the next vector (the same frame again), then nothing more: the loop is stalled
        t_capture_s = time.monotonic()
        fv = dataclasses.replace(fv, heartbeat=41, t_capture_s=t_capture_s,
                                 t_expiry_s=t_capture_s + 0.2)
        srv.publish_frame(frame, fv)
        srv.publish(fv)
        answers: list[tuple[float, dict, dict]] = []
        deadline = time.monotonic() + 10.0
        while True:
            t_f, feats = _get_json(srv.url + "api/features")
            _t, status = _get_json(srv.url + "api/status")
            answers.append((t_f, feats, status))
            if "DATA_STALE" in feats["flag_names"] and status["expired"]:
                break
            assert time.monotonic() < deadline, "the API never said stale"
            time.sleep(0.01)
        jpeg_expired = urllib.request.urlopen(srv.url + "frame.jpg", timeout=5).read()
    finally:
        srv.stop()
    assert "FEATURES_VALID" in before["flag_names"] and before["targets"][0]["valid"]
    valid = [t for t, f, _s in answers if "FEATURES_VALID" in f["flag_names"]]
    assert all(t < fv.t_expiry_s for t in valid), "/api/features VALID past the expiry"
    _t, feats, status = answers[-1]
    assert feats["heartbeat"] == 41 and feats["t_expiry_s"] == fv.t_expiry_s
    assert not any(t["valid"] for t in feats["targets"])
    assert {t["reason"] for t in feats["targets"]} == {"expired"}
    assert "SOURCE_OK" not in feats["flag_names"]
    assert not status["valid"] and status["source"] == {"ok": False, "stale": True}
    assert status["data_age_ms"] >= 200
    assert not any(t["valid"] for t in status["targets"])
    assert jpeg_expired != jpeg_valid  # the overlay is drawn again, under the expired status


def test_metrics_say_not_valid_and_stale_at_a_scrape_past_the_expiry() -> None:
    from daemon.drivers.http.metrics import Metrics

    def sample(text: str, name: str) -> list[float]:
        return [float(ln.split()[-1]) for ln in text.splitlines() if ln.startswith(name)]

    fresh, old = Metrics(), Metrics()
    fresh.observe(expiring_fv(3, 600.0))  # expires long after this test
    old.observe(expiring_fv(4, 0.12, age_s=1.0))  # handed over, then frozen past its expiry
    got_fresh, got_old = fresh.render().decode(), old.render().decode()
    assert sample(got_fresh, "sonotrack_target_valid{") and all(
        v == 1.0 for v in sample(got_fresh, "sonotrack_target_valid{"))
    assert sample(got_fresh, "sonotrack_data_stale ") == [0.0]
    assert sample(got_old, "sonotrack_target_valid{") and all(
        v == 0.0 for v in sample(got_old, "sonotrack_target_valid{"))
    assert sample(got_old, "sonotrack_data_stale ") == [1.0]
    assert sample(got_old, "sonotrack_source_ok ") == [0.0]
