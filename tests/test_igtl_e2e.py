"""A running daemon's OpenIGTLink output, received by a client nobody here wrote: Debian's
``openigtlink-examples`` ReceiveClient (C++, built here against ``libopenigtlink-dev``; it
checks every body's CRC before printing it).

The daemon tracks the phantom at 25 frames a second; the client must receive one STATUS
(daemon and target) and one TRANSFORM per processed frame: every TRANSFORM's time stamp is the
capture time of a valid frame in the feature log, they come at the source's 40 ms cadence,
and almost every valid frame of the window has its TRANSFORM (latest wins under load).
"""

from __future__ import annotations

import json
import re
import shutil
import statistics
import subprocess
import threading
from pathlib import Path

import pytest
from conftest import DaemonProcess, wait_until

pytestmark = pytest.mark.integration

EXAMPLE = Path("/usr/share/doc/openigtlink-examples/examples/Receiver/ReceiveClient.cxx")
HEADERS = Path("/usr/include/openigtlink")


@pytest.fixture(scope="module")
def receive_client(tmp_path_factory) -> Path:
    missing = [str(p) for p in (EXAMPLE, HEADERS) if not p.exists()]
    if shutil.which("g++") is None:
        missing.append("g++")
    assert not missing, f"install openigtlink-examples libopenigtlink-dev g++ (.ci/run): {missing}"
    out = tmp_path_factory.mktemp("igtl") / "ReceiveClient"
    subprocess.run(["g++", "-O1", "-o", str(out), str(EXAMPLE), f"-I{HEADERS}",
                    "-lOpenIGTLink"], check=True, capture_output=True, timeout=300)
    return out


class Client:
    """ReceiveClient with its output (stdout unbuffered, into the same pipe) parsed as it
    comes: one (time stamp, type, body lines) per message."""

    def __init__(self, binary: Path, port: int) -> None:
        argv = ["stdbuf", "-o0", str(binary), "127.0.0.1", str(port)]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True)
        self.messages: list[tuple[float, str, list[str]]] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        ts, typ, body = 0.0, "", []
        for line in self.proc.stdout:
            m = re.match(r"Time stamp: (\d+)\.(\d+)", line)
            if m:
                if typ:
                    with self._lock:
                        self.messages.append((ts, typ, body))
                ts, typ, body = float(f"{m.group(1)}.{m.group(2)}"), "", []
                continue
            m = re.match(r"Receiving (?:(\w+) data type\.|: (\w+))", line)
            if m:
                typ = m.group(1) or m.group(2)
            elif line.strip():
                body.append(line.strip())

    def of(self, typ: str) -> list[tuple[float, str, list[str]]]:
        with self._lock:
            return [m for m in self.messages if m[1] == typ]

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=10)


def test_the_cpp_client_receives_transform_and_status_at_25_per_second(
        tmp_path: Path, receive_client: Path, daemon_process) -> None:
    features = tmp_path / "features"
    cfg = tmp_path / "sonotrack.toml"
    cfg.write_text('[source.phantom]\nsequence = "lateral"\n'
                   f'[feature_log]\ndirectory = "{features}"\nflush = "every_frame"\n'
                   "[modbus.tcp]\nenabled = false\n[http]\nenabled = false\n"
                   "[igtl]\nenabled = true\nport = 0\n")
    d: DaemonProcess = daemon_process(cfg)
    port = d.port("igtl: OpenIGTLink server on 127.0.0.1:")
    client = Client(receive_client, port)
    try:
        wait_until(lambda: len(client.of("TRANSFORM")) >= 75, 60.0, 0.05,
                   "75 TRANSFORM messages", detail=lambda: d.tail())
    finally:
        client.close()
        d.stop()
    transforms = client.of("TRANSFORM")
    statuses = client.of("STATUS")
    # the C++ client prints a body only when its CRC is right
    assert all(any(ln.startswith("=====") for ln in body) for _, _, body in transforms)
    ok = [m for m in statuses if any(ln.startswith("Code      : 1") for ln in m[2])]
    assert len(ok) >= 2 * len(transforms) - 4  # the daemon's and the target's, per frame
    # each TRANSFORM stands for one valid frame of the feature log (its capture time)
    recs = [json.loads(x) for x in (features / "features.jsonl").read_text().splitlines()]
    valid = {round(r["wall_time_s"] - (r["t_publish_s"] - r["t_capture_s"]), 4): r
             for r in recs if "seq" in r and not r.get("heartbeat_only")
             and any(t["valid"] for t in r["targets"])}
    stamps = [round(ts, 4) for ts, _, _ in transforms]
    unmatched = [s for s in stamps if not any(abs(s - v) < 2e-4 for v in valid)]
    assert not unmatched, unmatched[:5]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    window = [v for v in valid if stamps[0] <= v <= stamps[-1]]
    assert len(transforms) >= 0.9 * len(window), (len(transforms), len(window))
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert statistics.median(gaps) == pytest.approx(0.040, abs=0.006)
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    print(f"TRANSFORM: {len(stamps)} at {rate:.1f}/s; STATUS OK: {len(ok)}; "
          f"valid frames in the window: {len(window)}")
