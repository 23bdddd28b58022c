"""The servo velocity in the serial telegram: its record in both formats, zero and VALID clear
whenever the command is not live (disabled, not valid, expired, the frame not valid), and
through a real socat pty pair, the writer process sending the values and then, at the
command's own expiry (before the features'), the same telegram with the servo zeroed."""

from __future__ import annotations

import dataclasses
import math
import time

import pytest
from test_expiry_serial_e2e import TimedReader
from test_modbus_peers import need_socat, pty_pair, truth_fv

from daemon.drivers.serial import (
    FORMAT_VERSION,
    SERVO_ACTIVE,
    SERVO_LIMITED,
    SERVO_VALID,
    SerialOutput,
    SerialStreamConfig,
    TelegramError,
    decode_ascii,
    decode_binary,
    encode_ascii,
    encode_binary,
    nmea_checksum,
    telegram_from,
)
from daemon.features import FeatureVector, StatusFlags
from daemon.registers.table import SERVO_FLAG_ACTIVE, SERVO_FLAG_LIMITED, SERVO_FLAG_VALID
from daemon.servo import ServoCommand

V = (1.5, -2.25, 0.75)


def _servo(valid: bool = True, active: bool = True, limited: bool = False,
           expiry_s: float = math.inf) -> ServoCommand:
    return ServoCommand(valid=valid, vx_mm_s=V[0] if valid else 0.0,
                        vy_mm_s=V[1] if valid else 0.0, wz_deg_s=V[2] if valid else 0.0,
                        t_expiry_s=expiry_s, active=active, limited=limited)


def _fv(seq: int = 7, servo: ServoCommand | None = None, **kw) -> FeatureVector:
    return dataclasses.replace(truth_fv(seq, **kw), servo=servo)


def _both(fv: FeatureVector, now_s: float = 0.0):
    tg = telegram_from(fv, now_s)
    return tg, decode_binary(encode_binary(tg)), decode_ascii(encode_ascii(tg))


@pytest.mark.unit
def test_the_servo_flags_are_the_registers_bits() -> None:
    assert (SERVO_VALID, SERVO_ACTIVE, SERVO_LIMITED) == (
        SERVO_FLAG_VALID, SERVO_FLAG_ACTIVE, SERVO_FLAG_LIMITED)
    assert FORMAT_VERSION == 2


@pytest.mark.unit
def test_a_valid_command_goes_out_with_its_values_in_both_formats() -> None:
    tg, b, a = _both(_fv(servo=_servo(limited=True)))
    assert tg.servo == V and tg.servo_flags == SERVO_VALID | SERVO_ACTIVE | SERVO_LIMITED
    assert b.servo == V and b.servo_flags == tg.servo_flags  # exact float32 values
    assert a.servo == pytest.approx(V, abs=5e-4) and a.servo_flags == tg.servo_flags
    # the targets before it decode as before
    assert len(b.targets) == 4 and all(r.flags & 1 for r in b.targets)
    assert a.targets[3].values == pytest.approx(b.targets[3].values, abs=5e-4)


@pytest.mark.unit
@pytest.mark.parametrize("case", ["no command", "disabled", "not valid", "frame not valid"])
def test_a_command_that_is_not_live_goes_out_zero_and_not_valid(case) -> None:
    fv = {
        "no command": _fv(servo=None),
        "disabled": _fv(servo=dataclasses.replace(_servo(valid=False), active=False)),
        "not valid": _fv(servo=_servo(valid=False)),
        # a valid command on a frame that is not valid is never sent valid
        "frame not valid": _fv(servo=_servo(), valid=False),
    }[case]
    active = SERVO_ACTIVE if case in ("not valid", "frame not valid") else 0
    for tg in _both(fv):
        assert tg.servo == (0.0, 0.0, 0.0)
        assert tg.servo_flags == active, case


@pytest.mark.unit
def test_an_expired_command_goes_out_zero_and_not_valid() -> None:
    t0 = time.monotonic()
    fv = dataclasses.replace(_fv(servo=_servo(expiry_s=t0 + 0.1)), t_expiry_s=t0 + 1.0)
    before = telegram_from(fv, t0 + 0.05)
    assert before.servo == V and before.servo_flags & SERVO_VALID
    # past the command's expiry, before the features': features valid, servo zero
    for tg in (*_both(fv, t0 + 0.1), telegram_from(fv.live(t0 + 0.2))):
        assert tg.servo == (0.0, 0.0, 0.0) and tg.servo_flags == SERVO_ACTIVE
        assert tg.flags & StatusFlags.FEATURES_VALID and tg.targets[0].flags & 1
    # the features expired too: everything zero
    gone = telegram_from(fv.live(t0 + 1.0))
    assert gone.servo == (0.0, 0.0, 0.0) and not gone.servo_flags & SERVO_VALID
    assert not gone.flags & StatusFlags.FEATURES_VALID


@pytest.mark.unit
def test_a_non_finite_velocity_is_not_sent_valid() -> None:
    bad = dataclasses.replace(_servo(), vx_mm_s=math.nan)
    tg, b, _a = _both(_fv(servo=bad))
    assert tg.servo == (0.0, 0.0, 0.0) and not b.servo_flags & SERVO_VALID


@pytest.mark.unit
def test_a_telegram_without_the_servo_fields_does_not_decode() -> None:
    tg = telegram_from(_fv(servo=_servo()))
    line = encode_ascii(tg).decode().strip()
    body = line[1:].rsplit("*", 1)[0].rsplit(",", 4)[0]  # the servo fields cut off
    with pytest.raises(TelegramError, match="fields"):
        decode_ascii(f"${body}*{nmea_checksum(body):02X}")
    data = bytearray(encode_binary(tg))
    data[4] = 1  # a version 1 telegram
    with pytest.raises(TelegramError):
        decode_binary(bytes(data))


#: the command's expiry after publication; the features' comes FEATURES_AFTER_S later
SERVO_TIMEOUT_S = 1.0
FEATURES_AFTER_S = 1.5


@need_socat
@pytest.mark.integration
def test_through_a_pty_the_servo_values_then_zero_at_the_commands_expiry(tmp_path) -> None:
    with pty_pair(tmp_path, "srv") as (a, b, _socat):
        far = TimedReader(b)
        far.start()
        out = SerialOutput(SerialStreamConfig(enabled=True, port=a, reopen_interval_s=0.1))
        try:
            out.start()
            seq = 0
            while far.wait_for(lambda _t, _tg: True, 0.1) is None:  # the writer is up
                seq += 1
                assert seq < 300, "no telegram from the writer"
                out.publish(_fv(seq))
            n0 = len(far.got)
            now = time.monotonic()
            t_servo, t_feat = now + SERVO_TIMEOUT_S, now + SERVO_TIMEOUT_S + FEATURES_AFTER_S
            fv = dataclasses.replace(_fv(1000, servo=_servo(expiry_s=t_servo)),
                                     t_expiry_s=t_feat)
            out.publish(fv)
            gone = far.wait_for(lambda _t, tg: tg.seq == 1000 and not tg.flags
                                & StatusFlags.FEATURES_VALID, 20.0, n0)
        finally:
            out.stop()
            far.stop()
    assert gone is not None, f"no expired telegram: {far.got[n0:]}"
    mine = [(t, tg) for t, tg in far.got[n0:] if tg.seq == 1000]
    assert far.bad == 0
    assert len(mine) == 3, mine  # the command, its expiry, the features' expiry
    (t1, live), (t2, servo_gone), (t3, feat_gone) = mine
    assert live.servo == V and live.servo_flags == SERVO_VALID | SERVO_ACTIVE
    assert t1 < t_servo
    # at the command's expiry, before the features': the servo zero, the features still valid
    assert t2 >= t_servo
    assert servo_gone.servo == (0.0, 0.0, 0.0) and servo_gone.servo_flags == SERVO_ACTIVE
    assert servo_gone.flags & StatusFlags.FEATURES_VALID
    assert servo_gone.targets == live.targets and servo_gone.heartbeat == live.heartbeat
    # and at the features' expiry, everything
    assert t3 >= t_feat
    assert feat_gone.servo == (0.0, 0.0, 0.0) and not feat_gone.servo_flags & SERVO_VALID
    assert all(v == 0.0 for r in feat_gone.targets for v in r.values)
