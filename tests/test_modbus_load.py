"""Load and abuse: 8 pymodbus clients polling the whole block at 100 Hz while frames are
published at 25 fps, every read checked to be exactly one frame; malformed traffic on TCP and
on the RTU line while well-behaved clients keep being served. (Rates are reported by
``make bench``, never asserted here.)"""

from __future__ import annotations

import os
import random
import shutil
import socket
import struct
import subprocess
import threading
import time

from conftest import wait_until
from test_modbus_peers import (
    expected_values,
    need_mbpoll,
    need_socat,
    pty_pair,
    publish_and_wait,
    running_modbus,
    truth_fv,
)

from bench.modbus_load import READS
from daemon import registers as rm
from daemon.features import FEATURE_FIELDS

# the float block in two reads, as `make bench`'s pollers read it (bench.modbus_load): status
# and targets 0, 1 (16..119), then targets 2, 3 (120..199)
FIRST, SECOND = READS


def check_first(d: dict) -> int:
    """One read of status + targets 0, 1 is one frame; returns its seq."""
    seq = d["frame_seq"]
    assert d["t0_frame_seq"] == seq and d["t1_frame_seq"] == seq, d
    assert d["heartbeat"] == seq & 0xFFFF  # truth_fv: heartbeat = seq
    assert d["dropped_frames"] == seq // 10 and d["deadline_misses"] == seq // 20
    for n in (0, 1):
        assert tuple(d[f"t{n}_{f}"] for f in FEATURE_FIELDS) == expected_values(seq, n), (seq, n)
    return seq


def check_second(d: dict) -> int:
    seq = d["t2_frame_seq"]
    assert d["t3_frame_seq"] == seq
    for n in (2, 3):
        assert tuple(d[f"t{n}_{f}"] for f in FEATURE_FIELDS) == expected_values(seq, n), (seq, n)
    return seq


class Poller(threading.Thread):
    """A client polling the whole block (two reads) at ``rate_hz``; records every failure."""

    def __init__(self, address: tuple[str, int], rate_hz: float, holding: bool) -> None:
        super().__init__(daemon=True)
        self.address, self.period_s, self.holding = address, 1.0 / rate_hz, holding
        self.stop_flag = threading.Event()
        self.reads = 0
        self.failures: list[str] = []
        self.seqs: list[int] = []

    def run(self) -> None:
        from pymodbus.client import ModbusTcpClient

        c = ModbusTcpClient(self.address[0], port=self.address[1], timeout=3, retries=0)
        if not c.connect():
            self.failures.append("connect")
            return
        read = c.read_holding_registers if self.holding else c.read_input_registers
        nxt = time.monotonic()
        try:
            while not self.stop_flag.is_set():
                try:
                    r1 = read(FIRST[0], count=FIRST[1])
                    r2 = read(SECOND[0], count=SECOND[1])
                    if r1.isError() or r2.isError():
                        self.failures.append(f"exception {r1} {r2}")
                        continue
                    s1 = check_first(rm.decode_block(r1.registers, FIRST[0]))
                    check_second(rm.decode_block(r2.registers, SECOND[0]))
                    if s1:  # seq 0 is the block before the first frame
                        if self.seqs and s1 < self.seqs[-1]:
                            self.failures.append(f"seq went back {self.seqs[-1]} -> {s1}")
                        self.seqs.append(s1)
                    self.reads += 1
                except AssertionError as err:
                    self.failures.append(f"inconsistent read: {err}")
                except Exception as err:  # noqa: BLE001 - a failed request is a failure
                    self.failures.append(f"{type(err).__name__}: {err}")
                nxt += self.period_s
                time.sleep(max(0.0, nxt - time.monotonic()))
        finally:
            c.close()


class Publisher(threading.Thread):
    def __init__(self, out, fps: float = 25.0) -> None:
        super().__init__(daemon=True)
        self.out, self.period_s = out, 1.0 / fps
        self.stop_flag = threading.Event()
        self.seq = 1

    def run(self) -> None:
        nxt = time.monotonic()
        while not self.stop_flag.is_set():
            self.out.publish(truth_fv(self.seq))
            self.seq += 1
            nxt += self.period_s
            time.sleep(max(0.0, nxt - time.monotonic()))


def _stop(pollers: list[Poller], pub: Publisher) -> None:
    """Stop the clients, then the publisher, waiting for each thread."""
    for p in pollers:
        p.stop_flag.set()
    for p in pollers:
        p.join(timeout=10)
    pub.stop_flag.set()
    pub.join(timeout=5)


def test_eight_clients_at_100_hz_every_read_is_one_frame() -> None:
    with running_modbus({"stale_after_s": 5.0}) as (out, _q):
        # the first frame is in before any client reads (the block before it is all zeros)
        publish_and_wait(out, truth_fv(1))
        pub = Publisher(out)
        pub.start()
        pollers = [Poller(out.tcp_address, 100.0, holding=bool(i % 2)) for i in range(8)]
        for p in pollers:
            p.start()
        t0 = time.monotonic()  # 3 s of load at least, longer until every client had its share
        wait_until(lambda: time.monotonic() - t0 >= 3.0
                   and all(p.reads >= 30 and len(set(p.seqs)) >= 10 for p in pollers),
                   60.0, 0.05, "every client to make 30 reads of 10 frames",
                   abort=lambda: next((f"client {i} stopped: {p.failures[:3]}"
                                       for i, p in enumerate(pollers) if not p.is_alive()), None),
                   )  # fmt: skip
        _stop(pollers, pub)
        for i, p in enumerate(pollers):
            assert p.failures == [], f"client {i}: {p.failures[:3]}"
            assert p.reads >= 30, f"client {i} made only {p.reads} reads"
            assert len(set(p.seqs)) >= 10, f"client {i} saw too few frames: {set(p.seqs)}"
        served = sum(p.reads for p in pollers) * 2
        # the server reports its counters 4 times a second
        wait_until(lambda: out.stats()["requests"] >= served, 20.0, 0.05, "the server's counters")
        assert out.stats()["requests"] >= served


def _mbap(tid: int, unit: int, pdu: bytes, proto: int = 0) -> bytes:
    return struct.pack(">HHHB", tid, proto, len(pdu) + 1, unit) + pdu


def _answer(s: socket.socket) -> bytes:
    s.settimeout(20)  # the answer may be slow on a loaded machine; it must come
    data = b""
    while len(data) < 9:
        chunk = s.recv(256)
        if not chunk:
            break
        data += chunk
    return data


def _fd_count() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_malformed_tcp_traffic_while_others_keep_being_served() -> None:
    rng = random.Random(4)
    with running_modbus({"stale_after_s": 5.0}) as (out, _q):
        host, port = out.tcp_address
        publish_and_wait(out, truth_fv(1))
        pub = Publisher(out)
        pub.start()
        good = [Poller((host, port), 50.0, holding=False) for _ in range(2)]
        for p in good:
            p.start()
        wait_until(lambda: all(p.reads >= 3 for p in good), 20.0, 0.05, "the good clients")
        fds_before = _fd_count()
        reads_before = sum(p.reads for p in good)
        idle: list[socket.socket] = []
        for round_ in range(10):
            # random bytes, then drop
            with socket.create_connection((host, port)) as s:
                s.sendall(rng.randbytes(rng.randint(1, 300)))
            # half a frame, then drop; half a frame, then keep the connection idle
            with socket.create_connection((host, port)) as s:
                s.sendall(_mbap(1, 1, struct.pack(">BHH", 4, 0, 10))[:5])
            s = socket.create_connection((host, port))
            s.sendall(_mbap(1, 1, struct.pack(">BHH", 3, 0, 10))[:9])
            idle.append(s)
            # an MBAP header announcing a huge frame, and a wrong protocol id
            with socket.create_connection((host, port)) as s:
                s.sendall(struct.pack(">HHHB", 1, 0, 0xFFFF, 1) + b"\x03\x00")
            with socket.create_connection((host, port)) as s:
                s.sendall(_mbap(2, 1, struct.pack(">BHH", 4, 0, 1), proto=7))
            # connections opened and dropped at once
            for _ in range(5):
                socket.create_connection((host, port)).close()
            # well-formed requests with bad function codes and addresses are answered
            with socket.create_connection((host, port)) as s:
                fc = rng.choice([7, 8, 11, 17, 20, 22, 23, 24, 43, 0x41, 0x64])
                s.sendall(_mbap(10 + round_, 1, struct.pack(">BHH", fc, 0, 1)))
                a = _answer(s)
                assert a[7] == fc | 0x80 and a[8] == 1, (fc, a)
                s.sendall(_mbap(20, 1, struct.pack(">BHH", 4, 60000, 2)))
                a = _answer(s)
                assert a[7] == 0x84 and a[8] == 2, a
                s.sendall(_mbap(21, 1, struct.pack(">BHH", 4, 20, 2)))  # and a good one
                a = _answer(s)
                assert a[7] == 4 and a[8] == 4, a
        # while the idle half-frame connections are still open, the good clients are served
        wait_until(lambda: sum(p.reads for p in good) - reads_before > 20, 30.0, 0.05,
                   "reads by the good clients during the abuse")
        reads_during = sum(p.reads for p in good) - reads_before
        for s in idle:
            s.close()
        reads_after = [p.reads for p in good]  # and after it
        wait_until(lambda: all(p.reads >= r + 5 for p, r in zip(good, reads_after, strict=True)),
                   20.0, 0.05, "reads after the abuse")
        _stop(good, pub)
        for i, p in enumerate(good):
            assert p.failures == [], f"client {i}: {p.failures[:3]}"
        assert reads_during > 20, "the good clients were not served during the abuse"
        # every abusive connection was released (no descriptor leak in the server)
        wait_until(lambda: _fd_count() <= fds_before + 2, 20.0, 0.05, "descriptors released")
        assert _fd_count() <= fds_before + 2


@need_socat
@need_mbpoll
def test_garbage_on_the_rtu_line_does_not_stop_the_server(tmp_path) -> None:
    rng = random.Random(7)
    with pty_pair(tmp_path) as (server_end, client_end, _p):
        overrides = {"tcp": {"enabled": True}, "rtu": {"enabled": True, "port": server_end,
                                                       "parity": "N"}}
        with running_modbus(overrides) as (out, _q):
            publish_and_wait(out, truth_fv(9))
            rtu = ["mbpoll", "-m", "rtu", "-b", "19200", "-P", "none", "-a", "1", "-0", "-1",
                   "-o", "2", "-t", "3:int", "-B", "-r", str(rm.BY_NAME["frame_seq"].address),
                   client_end]
            import serial

            for _ in range(5):
                with serial.Serial(client_end, 19200, timeout=0) as line:
                    line.write(rng.randbytes(rng.randint(1, 64)))  # noise
                    line.write(bytes([1, 4, 0, 20]))  # half a request
                time.sleep(0.1)
                # a master retries; within a few tries it is answered again
                for _attempt in range(4):
                    r = subprocess.run(rtu, capture_output=True, text=True, timeout=10)
                    if r.returncode == 0:
                        break
                assert r.returncode == 0, r.stdout + r.stderr
                assert "[20]: \t9" in r.stdout
            # and the TCP side kept serving throughout
            from pymodbus.client import ModbusTcpClient

            c = ModbusTcpClient(*out.tcp_address[:1], port=out.tcp_address[1], timeout=2)
            assert c.connect()
            assert not c.read_input_registers(0, count=10).isError()
            c.close()


# --------------------------------------------------------------------------- the network side
def _read_pdu(s: socket.socket) -> tuple[int, bytes]:
    """One reply: (transaction id, PDU)."""
    head = _recv_exactly(s, 7)
    tid, _proto, length, _unit = struct.unpack(">HHHB", head)
    return tid, _recv_exactly(s, length - 1)


def _recv_exactly(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        assert chunk, f"closed after {len(buf)} of {n} bytes"
        buf += chunk
    return buf


def _closed_by_server(s: socket.socket, timeout_s: float = 20.0) -> bool:
    """Whether the server closes ``s`` (EOF or reset) within ``timeout_s``."""
    s.settimeout(timeout_s)
    try:
        while s.recv(4096):
            pass
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False
    return True


def _pymodbus_reads(address: tuple[str, int], n: int = 3) -> None:
    from pymodbus.client import ModbusTcpClient

    c = ModbusTcpClient(address[0], port=address[1], timeout=5, retries=0)
    assert c.connect()
    try:
        for _ in range(n):
            r = c.read_input_registers(rm.BY_NAME["frame_seq"].address, count=2)
            assert not r.isError(), r
    finally:
        c.close()


def _mbpoll_tcp(out) -> list[str]:
    """mbpoll reading frame_seq once over TCP."""
    host, port = out.tcp_address
    return ["mbpoll", "-m", "tcp", "-p", str(port), "-a", "1", "-0", "-1", "-o", "5",
            "-t", "3:int", "-B", "-r", str(rm.BY_NAME["frame_seq"].address), host]


def test_every_pipelined_request_in_a_segment_is_answered_in_order() -> None:
    with running_modbus({"stale_after_s": 60.0}) as (out, _q):
        publish_and_wait(out, truth_fv(5))
        seq_at = rm.BY_NAME["frame_seq"].address
        with socket.create_connection(out.tcp_address, timeout=20) as s:
            for seg in range(120):  # 4 requests per segment, 480 in all
                s.sendall(b"".join(_mbap(4 * seg + i, 1, struct.pack(">BHH", 4, seq_at, 2))
                                   for i in range(4)))
            for tid in range(480):
                got_tid, pdu = _read_pdu(s)
                assert got_tid == tid and pdu == bytes([4, 4, 0, 0, 0, 5]), (tid, got_tid, pdu)
            # a request with its successor's first half in the same segment, then the rest
            two = _mbap(900, 1, struct.pack(">BHH", 3, seq_at, 2)) * 2
            s.sendall(two[:15])
            s.sendall(two[15:])
            assert [_read_pdu(s)[0] for _ in range(2)] == [900, 900]
        _pymodbus_reads(out.tcp_address)


def test_a_lying_header_closes_that_connection_only_with_rate_limited_lines(caplog) -> None:
    lies = [struct.pack(">HHHB", 9, 1, 6, 1), struct.pack(">HHHB", 9, 0, 1, 1),
            struct.pack(">HHHB", 9, 0, 0, 1), struct.pack(">HHHB", 9, 0, 260, 1)]
    with running_modbus({"stale_after_s": 60.0}) as (out, _q):
        publish_and_wait(out, truth_fv(6))
        with socket.create_connection(out.tcp_address, timeout=20) as bystander:
            for k in range(20):
                with socket.create_connection(out.tcp_address, timeout=20) as s:
                    # a good request, then the lie, in one segment: the first is answered
                    s.sendall(_mbap(k, 1, struct.pack(">BHH", 4, 20, 2)) + lies[k % 4]
                              + b"\x04\x00\x00\x00\x01")
                    assert _read_pdu(s) == (k, bytes([4, 4, 0, 0, 0, 6]))
                    assert _closed_by_server(s), f"lie {k % 4} left the connection open"
            # the other connection is still served
            bystander.sendall(_mbap(77, 1, struct.pack(">BHH", 4, 20, 2)))
            assert _read_pdu(bystander) == (77, bytes([4, 4, 0, 0, 0, 6]))
        _pymodbus_reads(out.tcp_address)
        if shutil.which("mbpoll"):
            r = subprocess.run(_mbpoll_tcp(out), capture_output=True, text=True, timeout=30)
            assert r.returncode == 0 and "[20]: \t6" in r.stdout, r.stdout + r.stderr
        wait_until(lambda: out.stats().get("header_errors") == 20, 20.0, 0.05, "20 header errors")
    lines = [r for r in caplog.records if "MBAP header" in r.getMessage()]
    assert 1 <= len(lines) <= 3, [r.getMessage() for r in lines]


def test_an_idle_connection_is_closed_a_busy_one_is_not() -> None:
    with running_modbus({"tcp": {"idle_timeout_s": 0.5}}) as (out, _q):
        busy = socket.create_connection(out.tcp_address, timeout=20)
        silent = socket.create_connection(out.tcp_address, timeout=20)
        half = socket.create_connection(out.tcp_address, timeout=20)
        half.sendall(_mbap(1, 1, struct.pack(">BHH", 4, 0, 1))[:9])  # half a request, then quiet
        silent.setblocking(False)
        tid = 0

        def idle_ones_closed() -> bool:
            nonlocal tid
            tid += 1  # the busy client keeps asking meanwhile (paced by its answers)
            busy.sendall(_mbap(tid & 0xFFFF, 1, struct.pack(">BHH", 4, 0, 1)))
            assert _read_pdu(busy)[0] == tid & 0xFFFF
            return out.stats().get("idle_closed") == 2

        try:
            wait_until(idle_ones_closed, 30.0, 0.01, "the two idle connections to be closed")
            assert _closed_by_server(silent, 5.0) and _closed_by_server(half, 5.0)
            busy.sendall(_mbap(1, 1, struct.pack(">BHH", 4, 0, 1)))
            assert _read_pdu(busy)[0] == 1  # still open and served
        finally:
            for s in (busy, silent, half):
                s.close()


def test_connections_beyond_the_cap_are_refused_at_once() -> None:
    from pymodbus.client import ModbusTcpClient

    with running_modbus({"tcp": {"max_connections": 3}}) as (out, _q):
        held = [socket.create_connection(out.tcp_address, timeout=20) for _ in range(3)]
        for i, s in enumerate(held):  # each one admitted and served
            s.sendall(_mbap(i, 1, struct.pack(">BHH", 4, 0, 1)))
            assert _read_pdu(s)[0] == i
        extra = socket.create_connection(out.tcp_address, timeout=20)
        extra.sendall(_mbap(50, 1, struct.pack(">BHH", 4, 0, 1)))
        assert _closed_by_server(extra, 20.0)
        extra.close()
        c = ModbusTcpClient(out.tcp_address[0], port=out.tcp_address[1], timeout=2, retries=0)
        try:
            c.connect()
            try:
                refused = c.read_input_registers(0, count=1).isError()
            except Exception:  # noqa: BLE001 - the client reports the closed connection so
                refused = True
            assert refused
        finally:
            c.close()
        if shutil.which("mbpoll"):  # a third-party master is refused too
            r = subprocess.run(_mbpoll_tcp(out), capture_output=True, text=True, timeout=30)
            assert r.returncode != 0, r.stdout
        wait_until(lambda: out.stats().get("over_cap", 0) >= 2, 20.0, 0.05, "refusals counted")
        held.pop().close()  # a slot frees: the next client is served
        wait_until(lambda: out.stats().get("open_connections") == 2, 20.0, 0.05, "slot freed")
        _pymodbus_reads(out.tcp_address)
        if shutil.which("mbpoll"):  # served once the server has seen that client go
            wait_until(lambda: subprocess.run(_mbpoll_tcp(out), capture_output=True,
                                              timeout=30).returncode == 0,
                       20.0, 0.1, "mbpoll to be served")
        for s in held:
            s.close()


@need_socat
def test_rtu_requests_back_to_back_and_after_noise_are_answered_in_order(tmp_path) -> None:
    import serial

    from daemon.drivers.modbus.framing import RtuFramer, rtu

    with pty_pair(tmp_path) as (server_end, client_end, _p):
        overrides = {"tcp": {"enabled": False},
                     "rtu": {"enabled": True, "port": server_end, "parity": "N"}}
        with running_modbus(overrides) as (out, _q):
            publish_and_wait(out, truth_fv(11))
            seq_at = rm.BY_NAME["frame_seq"].address
            reqs = [rtu(1, struct.pack(">BHH", 4, seq_at, 2)),
                    rtu(7, struct.pack(">BHH", 4, seq_at, 2)),  # another device: no answer
                    rtu(1, struct.pack(">BHH", 2, 16, 4)),
                    rtu(1, struct.pack(">BHH", 4, 60000, 1))]
            with serial.Serial(client_end, 19200, timeout=0.2) as line:
                line.write(b"\x01\x04\x00" + b"".join(reqs))  # noise, then 4 in one write
                buf, got = b"", []
                framer = RtuFramer()  # replies of these codes frame like requests do not;
                deadline = time.monotonic() + 20.0  # so they are cut by their own lengths
                while len(got) < 3 and time.monotonic() < deadline:
                    buf += line.read(256)
                    for n in (9, 6, 5):
                        if len(buf) >= n and framer and _crc_ok(buf[:n]):
                            got.append(buf[:n])
                            buf = buf[n:]
                            break
            assert got[0][:7] == bytes([1, 4, 4, 0, 0, 0, 11])
            assert got[1][:4] == bytes([1, 2, 1, 0b1111])
            assert got[2][:3] == bytes([1, 0x84, 2])


def _crc_ok(frame: bytes) -> bool:
    from daemon.drivers.modbus.framing import crc16

    return crc16(frame) == 0


def test_accept_out_of_descriptors_backs_off_with_few_lines_and_recovers(caplog) -> None:
    """The server process's descriptor limit lowered (prlimit) to what it holds: accept fails
    with EMFILE; the server backs off with a few lines instead of a flood, keeps serving the
    connections it has, and accepts again once descriptors are free."""
    import resource

    with running_modbus({"stale_after_s": 60.0}) as (out, _q):
        publish_and_wait(out, truth_fv(3))
        pid = out.server_pid
        assert pid is not None
        kept = socket.create_connection(out.tcp_address, timeout=20)
        kept.sendall(_mbap(1, 1, struct.pack(">BHH", 4, 20, 2)))
        assert _read_pdu(kept)[0] == 1
        old = resource.prlimit(pid, resource.RLIMIT_NOFILE)
        in_use = len(os.listdir(f"/proc/{pid}/fd"))
        resource.prlimit(pid, resource.RLIMIT_NOFILE, (in_use, old[1]))
        try:
            waiting = [socket.create_connection(out.tcp_address, timeout=20) for _ in range(5)]
            wait_until(lambda: out.stats().get("accept_errors", 0) >= 2, 30.0, 0.05,
                       "accept to fail for want of descriptors")
            kept.sendall(_mbap(2, 1, struct.pack(">BHH", 4, 20, 2)))  # still served
            assert _read_pdu(kept)[0] == 2
        finally:
            resource.prlimit(pid, resource.RLIMIT_NOFILE, old)
        for i, s in enumerate(waiting):  # accepted from the backlog once descriptors are free
            s.sendall(_mbap(10 + i, 1, struct.pack(">BHH", 4, 20, 2)))
            assert _read_pdu(s)[0] == 10 + i
            s.close()
        kept.close()
    lines = [r.getMessage() for r in caplog.records if "accepting a connection" in r.getMessage()]
    assert 1 <= len(lines) <= 3, lines
    assert not any("Traceback" in r.getMessage() for r in caplog.records)
