"""The OpenIGTLink output on real sockets: what a valid, a not-valid and an expiring target
send, a client that reads nothing, the port taken, and pyigtl's own client."""

from __future__ import annotations

import dataclasses
import math
import socket
import time

import numpy as np
import pyigtl
import pytest
from conftest import wait_until
from igtl_support import Reader

from daemon.drivers.igtl import Calibration, IgtlConfig, IgtlOutput
from daemon.errors import OutputError
from daemon.features import FeatureVector, StatusFlags, TargetFeatures, TargetStatus
from daemon.frames import Frame

CONTOUR = tuple((300.0 + 20 * math.cos(a), 240.0 + 10 * math.sin(a))
                for a in np.linspace(0, 2 * math.pi, 16, endpoint=False))


def target(valid: bool = True) -> TargetFeatures:
    # the image area's corner at (112, 48) px, 0.1 mm/px
    return TargetFeatures(0, TargetStatus.TRACKING if valid else TargetStatus.LOST, valid,
                          cx_px=300.0, cy_px=240.0, cx_mm=18.8, cy_mm=19.2, theta_mm_deg=30.0,
                          area_mm2=6.0, reason="" if valid else "lost: area jump",
                          contour_px=CONTOUR)


def vector(valid: bool = True, expiry_in_s: float = 10.0, seq: int = 1) -> FeatureVector:
    now = time.monotonic()
    flags = StatusFlags.RUNNING | StatusFlags.SOURCE_OK
    if valid:
        flags |= StatusFlags.FEATURES_VALID | StatusFlags.TARGET_ACQUIRED
    return FeatureVector(seq=seq, heartbeat=seq, t_capture_s=now, t_publish_s=now,
                         wall_time_s=time.time(), flags=flags, t_expiry_s=now + expiry_in_s,
                         targets=(target(valid),))


@pytest.fixture
def server():
    out = IgtlOutput(IgtlConfig(enabled=True, port=0), Calibration(0.1, 0.1))
    out.start()
    yield out
    out.stop()


def connected(out: IgtlOutput, n: int = 1) -> None:
    wait_until(lambda: len(out._clients) >= n, 10.0)


def test_a_valid_target_sends_status_transform_and_contour(server) -> None:
    r = Reader(server.port)
    connected(server)
    server.publish(vector())
    msgs = r.read_until(lambda m: m.type == "POLYDATA", 10.0)
    assert all(m.crc_ok for m in msgs)
    by = {(m.type, m.device): m for m in msgs}
    assert by[("STATUS", "sonotrack")].status()[0] == 1
    assert by[("STATUS", "sonotrack/target0")].status()[0] == 1
    m = by[("TRANSFORM", "sonotrack/target0")].matrix()
    assert m[:3, 3] == pytest.approx([18.8, 19.2, 0.0], abs=1e-5)
    # the first column is the major axis, 30 deg counter-clockwise on screen (y down)
    assert m[:3, 0] == pytest.approx([math.cos(math.pi / 6), -0.5, 0.0], abs=1e-6)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)
    pts, lines = by[("POLYDATA", "sonotrack/contour0")].polydata()
    assert len(pts) == 16 and list(lines) == [17, *range(16), 0]  # one closed line
    assert pts[0] == pytest.approx([(320.0 - 112) * 0.1, (240.0 - 48) * 0.1, 0.0], abs=1e-4)
    r.close()


def test_a_not_valid_target_sends_a_status_never_a_transform(server) -> None:
    r = Reader(server.port)
    connected(server)
    server.publish(vector(valid=False))
    msgs = r.read_until(lambda m: m.device == "sonotrack/target0", 10.0)
    server.publish_heartbeat(vector(valid=True))  # a heartbeat repeats no TRANSFORM either
    msgs += r.read_until(lambda m: m.device == "sonotrack/target0" and m.status()[0] == 1, 10.0)
    assert not [m for m in msgs if m.type == "TRANSFORM"]
    lost = next(m for m in msgs if m.device == "sonotrack/target0")
    code, flags, name, text = lost.status()
    assert code == 13 and name == "LOST" and "area jump" in text
    assert not flags & StatusFlags.FEATURES_VALID
    r.close()


def test_the_expiry_sends_time_out_statuses_on_its_own_clock(server) -> None:
    r = Reader(server.port)
    connected(server)
    server.publish(vector(expiry_in_s=0.3))
    first = r.read_until(lambda m: m.type == "TRANSFORM", 10.0)
    assert first
    later = r.read_until(lambda m: m.device == "sonotrack" and m.status()[0] == 7, 10.0)
    assert not [m for m in later if m.type == "TRANSFORM"]
    code, flags, name, _ = later[-1].status()
    assert flags & StatusFlags.DATA_STALE and not flags & StatusFlags.FEATURES_VALID
    assert name == "DATA_STALE"
    assert server.expired_sends >= 1
    r.close()


def test_an_expired_vector_never_sends_its_transform(server) -> None:
    r = Reader(server.port)
    connected(server)
    server.publish(vector(expiry_in_s=-0.01))
    msgs = r.read_until(lambda m: m.device == "sonotrack/target0", 10.0)
    assert msgs[-1].status()[0] == 7 and not [m for m in msgs if m.type == "TRANSFORM"]
    r.close()


def test_a_client_that_reads_nothing_costs_only_itself() -> None:
    """IMAGE messages (300 kB each) fill a client that never reads: its vectors are skipped
    (latest wins), publish never waits, and another client gets the newest at once."""
    server = IgtlOutput(IgtlConfig(enabled=True, port=0, image_fps=25.0), Calibration())
    server.start()
    stuck = socket.create_connection(("127.0.0.1", server.port))
    try:
        connected(server)
        image = np.random.default_rng(1).integers(0, 255, (480, 640), dtype=np.uint8)
        for k in range(400):
            sent = server.sent_packets
            fv = vector(seq=k)
            server.publish_frame(Frame(image, k, fv.t_capture_s + k), fv)
            server.publish(fv)
            wait_until(lambda s=sent: server.sent_packets > s, 10.0)
            if server.skipped_packets > 0:
                break
        assert server.skipped_packets > 0
        r = Reader(server.port)
        connected(server, 2)
        server.publish(vector(seq=5000))
        msgs = r.read_until(lambda m: m.type == "TRANSFORM", 10.0)
        assert all(m.crc_ok for m in msgs)
        r.close()
    finally:
        stuck.close()
        server.stop()


def test_the_port_taken_is_one_line() -> None:
    with socket.create_server(("127.0.0.1", 0)) as taken:
        out = IgtlOutput(IgtlConfig(enabled=True, port=taken.getsockname()[1]), Calibration())
        with pytest.raises(OutputError, match=r"^igtl: cannot listen on 127\.0\.0\.1:\d+ "
                           r"\(igtl.host, igtl.port\): "):
            out.start()


def test_pyigtl_client_receives_the_transform(server) -> None:
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=server.port)
    try:
        connected(server)
        server.publish(vector())

        def got():
            server.publish(vector())
            return client.wait_for_message("sonotrack/target0", timeout=0.2)

        msg = wait_until(got, 20.0)
        assert msg.message_type == "TRANSFORM"
        assert np.asarray(msg.matrix)[:2, 3] == pytest.approx([18.8, 19.2], abs=1e-5)
    finally:
        client.stop()


def test_the_servo_velocity_goes_as_a_string_until_its_expiry(server) -> None:
    from daemon.servo import ServoCommand

    r = Reader(server.port)
    connected(server)
    fv = vector()
    live = ServoCommand(valid=True, vx_mm_s=1.5, vy_mm_s=-0.25, wz_deg_s=2.0,
                        t_s=fv.t_capture_s, t_expiry_s=fv.t_capture_s + 60.0, active=True)
    server.publish(dataclasses.replace(fv, servo=live))
    msgs = r.read_until(lambda m: m.type == "STRING", 10.0)
    text = msgs[-1].body[4:].decode()  # encoding, length, then the text
    assert msgs[-1].device == "sonotrack/servo"
    assert text == "valid=1 vx_mm_s=1.5000 vy_mm_s=-0.2500 wz_deg_s=2.0000"
    old = dataclasses.replace(live, t_expiry_s=fv.t_capture_s - 1.0)
    server.publish(dataclasses.replace(vector(seq=2), servo=old))
    msgs = r.read_until(lambda m: m.type == "STRING", 10.0)
    assert msgs[-1].body[4:].decode().startswith("valid=0 vx_mm_s=0.0000 vy_mm_s=0.0000")
    r.close()


def test_point_contour_and_image_at_its_own_rate() -> None:
    server = IgtlOutput(IgtlConfig(enabled=True, port=0, contour="point", image_fps=5.0),
                        Calibration(0.1, 0.2))
    server.start()
    r = Reader(server.port)
    try:
        connected(server)
        image = np.arange(480 * 640, dtype=np.uint32).reshape(480, 640).astype(np.uint8)
        fv = vector()
        server.publish_frame(Frame(image, 1, 100.0), fv)
        server.publish(fv)
        msgs = r.read_until(lambda m: m.type == "IMAGE", 10.0)
        point = next(m for m in msgs if m.type == "POINT")
        assert point.device == "sonotrack/contour0" and len(point.body) == 16 * 136
        img = pyigtl.ImageMessage()
        img._unpack_content(msgs[-1].body)
        assert img.image.shape[-2:] == (480, 640) and np.array_equal(img.image[0], image)
        # spacing sx, sy; the corner learnt from the target (cx_px - cx_mm / sx)
        assert img.ijk_to_world_matrix[0, 0] == pytest.approx(0.1)
        assert img.ijk_to_world_matrix[1, 1] == pytest.approx(0.2)
        assert img.world_coordinate_system == "ras"  # the TRANSFORMs' frame, not flipped
        x0 = 300.0 - 18.8 / 0.1
        assert img.ijk_to_world_matrix[0, 3] == pytest.approx(-x0 * 0.1, abs=1e-4)
        # 5 a second: a frame 0.1 s later sends no IMAGE
        server.publish_frame(Frame(image, 2, 100.1), fv)
        server.publish(vector(seq=2))
        later = r.read_until(lambda m: m.type == "TRANSFORM", 10.0)
        assert not [m for m in later if m.type == "IMAGE"]
    finally:
        r.close()
        server.stop()
