"""Modbus polling load: ``sonotrackd run`` on the phantom at 25 fps, read by 8 pymodbus clients.

After a warm-up, ``SONOTRACK_MODBUS_BENCH_S`` seconds (default 20) without clients and as many
with 8 clients each polling the whole read block (two requests: input registers 16..119 and
120..199) at 100 Hz, alternating in five slices each so that a disturbance is as likely to hit
either; then half as long with the same 8 clients back to back (no pause). Reported per
phase: requests served per second, request latency p50/p99 seen by the clients, block reads
that mixed two frames (``frame_seq`` copies disagreeing; must be 0), failed requests, and the
loop's own processing time and latency (from the daemon's feature log, definitions of
``daemon.watchdog``). The target: the loop's p99 processing time under the 100 Hz load within
20 % of the unloaded one.

On a machine with two or more cores the daemon is pinned to core 0 and the clients (this
process) to core 1, as a PLC would poll from another machine.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.daemon_proc import Daemon, fmt, read_feature_log, split_cores, write_config
from daemon import registers as rm

PHASE_S = float(os.environ.get("SONOTRACK_MODBUS_BENCH_S", "20"))
WARMUP_S = 5.0
CLIENTS = 8
RATE_HZ = 100.0
ROUNDS = 5
TARGET_P99_INCREASE = 0.20
# the float block as two FC04 reads (start, count), each within the 125 registers a read may
# take: status and targets 0-1, then targets 2-3 (up to the integer block)
READS = (
    (rm.STATUS_BASE, rm.TARGET_BASE + 2 * rm.TARGET_STRIDE - rm.STATUS_BASE),
    (rm.TARGET_BASE + 2 * rm.TARGET_STRIDE, 2 * rm.TARGET_STRIDE),
)
assert READS[1][0] + READS[1][1] == rm.INT_STATUS_BASE
assert all(n <= rm.MAX_READ_COUNT for _, n in READS)


class _Poller(threading.Thread):
    def __init__(self, port: int, rate_hz: float | None) -> None:
        super().__init__(daemon=True)
        self.port, self.period_s = port, (1.0 / rate_hz if rate_hz else 0.0)
        self.stop_flag = threading.Event()
        self.latencies_s: list[float] = []
        self.inconsistent = 0
        self.failed = 0

    def run(self) -> None:
        from pymodbus.client import ModbusTcpClient

        first, second = READS
        f = rm.BY_NAME
        c = ModbusTcpClient("127.0.0.1", port=self.port, timeout=2, retries=0)
        if not c.connect():
            self.failed += 1
            return
        nxt = time.monotonic()
        try:
            while not self.stop_flag.is_set():
                try:
                    t0 = time.perf_counter()
                    r1 = c.read_input_registers(first[0], count=first[1])
                    t1 = time.perf_counter()
                    r2 = c.read_input_registers(second[0], count=second[1])
                    t2 = time.perf_counter()
                except Exception:  # noqa: BLE001 - counted
                    self.failed += 1
                    continue
                if r1.isError() or r2.isError():
                    self.failed += 1
                    continue
                self.latencies_s += [t1 - t0, t2 - t1]
                seqs1 = {rm.decode_field(f[n], r1.registers, first[0])
                         for n in ("frame_seq", "t0_frame_seq", "t1_frame_seq")}
                seqs2 = {rm.decode_field(f[n], r2.registers, second[0])
                         for n in ("t2_frame_seq", "t3_frame_seq")}
                if len(seqs1) != 1 or len(seqs2) != 1:
                    self.inconsistent += 1
                if self.period_s:
                    nxt += self.period_s
                    time.sleep(max(0.0, nxt - time.monotonic()))
        finally:
            c.close()


def _phase(port: int, rate_hz: float | None, duration_s: float) -> dict:
    pollers = [_Poller(port, rate_hz) for _ in range(CLIENTS)]
    t_start = time.time()
    for p in pollers:
        p.start()
    time.sleep(duration_s)
    for p in pollers:
        p.stop_flag.set()
    for p in pollers:
        p.join(timeout=10)
    t_end = time.time()
    lat = np.array([x for p in pollers for x in p.latencies_s]) * 1e3
    return {
        "t": (t_start, t_end),
        "lat_ms": lat,
        "requests_per_s": len(lat) / (t_end - t_start),
        "lat_p50_ms": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "lat_p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "inconsistent": sum(p.inconsistent for p in pollers),
        "failed": sum(p.failed for p in pollers),
    }


def _merge(parts: list[dict]) -> dict:
    lat = np.concatenate([p["lat_ms"] for p in parts])
    duration_s = sum(p["t"][1] - p["t"][0] for p in parts)
    return {
        "t": [p["t"] for p in parts],
        "requests_per_s": len(lat) / duration_s,
        "lat_p50_ms": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "lat_p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "inconsistent": sum(p["inconsistent"] for p in parts),
        "failed": sum(p["failed"] for p in parts),
    }


def _loop_stats(recs: list[dict], windows: list[tuple[float, float]]) -> dict:
    sel = [r for r in recs if any(a <= r["wall_time_s"] <= b for a, b in windows)]
    tracked = [r for r in sel if r["flags"] & 8]  # frames with valid features
    nan = float("nan")

    def pct(rows: list[dict], key: str, q: float) -> float:
        return float(np.percentile([r[key] for r in rows], q)) if rows else nan

    return {
        "frames": len(sel),
        "valid": len(tracked),
        "proc_p50_ms": pct(sel, "proc_ms", 50),
        "proc_p99_ms": pct(sel, "proc_ms", 99),
        "proc_p99_tracked_ms": pct(tracked, "proc_ms", 99),
        "latency_p99_ms": pct(sel, "latency_ms", 99),
    }


def measure(phase_s: float = PHASE_S, server_off_loop_core: bool = False) -> dict:
    """Run the daemon and the three phases; the numbers as a dict.

    With ``server_off_loop_core`` the Modbus server process runs on the clients' core
    (``modbus.server_cpus``), the deployment the README recommends on a two-core cart.
    """
    workdir = Path(tempfile.mkdtemp(prefix="mbbench", dir="/tmp"))
    daemon_cpu, client_cpu = split_cores()
    server = (
        f"[modbus]\nserver_cpus = [{client_cpu}]\n"
        if server_off_loop_core and client_cpu is not None
        else ""
    )
    cfg = write_config(
        workdir,
        server + '[modbus.tcp]\nhost = "127.0.0.1"\nport = 0\n[http]\nenabled = false\n',
    )
    load_before = os.getloadavg()[0]
    pattern = r"modbus: TCP on 127\.0\.0\.1:(\d+)"
    with Daemon(cfg, pattern, daemon_cpu, client_cpu, "modbus bench") as d:
        port = d.port
        time.sleep(WARMUP_S)
        # idle and loaded alternate in ROUNDS slices, so a disturbance (another process, a
        # re-acquisition) is as likely to fall into either
        idle_t: list[tuple[float, float]] = []
        loaded_parts: list[dict] = []
        for _ in range(ROUNDS):
            t0 = time.time()
            time.sleep(phase_s / ROUNDS)
            idle_t.append((t0, time.time()))
            loaded_parts.append(_phase(port, RATE_HZ, phase_s / ROUNDS))
        idle = {"t": idle_t, "requests_per_s": 0.0}
        loaded = _merge(loaded_parts)
        saturated = _phase(port, None, phase_s / 2)
        saturated["t"] = [saturated["t"]]
        time.sleep(1.5)  # the feature log flushes every second
    recs = read_feature_log(workdir / "features")
    shutil.rmtree(workdir, ignore_errors=True)
    out = {
        "pinned": daemon_cpu is not None,
        "phase_s": phase_s,
        "loadavg": load_before,
        "server_moved": bool(server),
    }
    for name, ph in (("idle", idle), ("loaded", loaded), ("saturated", saturated)):
        ph = {k: v for k, v in ph.items() if k != "lat_ms"}
        out[name] = {**ph, **_loop_stats(recs, ph["t"])}
    # per slice pair: p99 loaded / p99 idle; the median is robust to one disturbed slice
    ratios = []
    for ti, tl in zip(idle["t"], loaded["t"], strict=True):
        pi = _loop_stats(recs, [ti])["proc_p99_ms"]
        pl = _loop_stats(recs, [tl])["proc_p99_ms"]
        if pi > 0:
            ratios.append(pl / pi)
    out["slice_ratio_median"] = float(np.median(ratios)) if ratios else float("nan")
    return out


def run() -> str:
    return "\n\n".join(_table(measure(server_off_loop_core=moved)) for moved in (False, True))


def _table(r: dict) -> str:
    i, l, s = r["idle"], r["loaded"], r["saturated"]
    change = l["proc_p99_ms"] / i["proc_p99_ms"] - 1.0 if i["proc_p99_ms"] > 0 else float("nan")
    met = "met" if change <= TARGET_P99_INCREASE else "**missed**"
    ok = "met" if l["inconsistent"] == 0 and s["inconsistent"] == 0 else "**missed**"
    where = ("daemon pinned to core 0, clients to core 1" if r["pinned"]
             else "one core shared by daemon and clients")
    where += (
        "; Modbus server process on core 1 (modbus.server_cpus)"
        if r["server_moved"]
        else "; Modbus server process on the daemon's core (default: inherited)"
    )
    rows = [
        ("requests/s served", "0", fmt(l["requests_per_s"], 0), fmt(s["requests_per_s"], 0),
         f"offered {CLIENTS} x 2 x {RATE_HZ:g}"),
        ("request latency p50 / p99 (ms)", "-",
         f"{fmt(l['lat_p50_ms'])} / {fmt(l['lat_p99_ms'])}",
         f"{fmt(s['lat_p50_ms'])} / {fmt(s['lat_p99_ms'])}", ""),
        ("block reads mixing two frames", "-", str(l["inconsistent"]), str(s["inconsistent"]),
         f"0: {ok}"),
        ("failed requests", "-", str(l["failed"]), str(s["failed"]), "0"),
        ("loop processing p50 / p99 (ms)",
         f"{fmt(i['proc_p50_ms'])} / {fmt(i['proc_p99_ms'])}",
         f"{fmt(l['proc_p50_ms'])} / {fmt(l['proc_p99_ms'])}",
         f"{fmt(s['proc_p50_ms'])} / {fmt(s['proc_p99_ms'])}", ""),
        ("loop processing p99, frames with valid features (ms)",
         fmt(i["proc_p99_tracked_ms"]), fmt(l["proc_p99_tracked_ms"]),
         fmt(s["proc_p99_tracked_ms"]), ""),
        ("loop p99 change vs no load", "", f"{change * 100:+.0f} %", "",
         f"<= +{TARGET_P99_INCREASE * 100:.0f} %: {met}"),
        (f"same, median over {ROUNDS} alternating slice pairs", "",
         f"{(r['slice_ratio_median'] - 1) * 100:+.0f} %", "", ""),
        ("loop latency p99 (ms)", fmt(i["latency_p99_ms"]), fmt(l["latency_p99_ms"]),
         fmt(s["latency_p99_ms"]), ""),
        ("frames processed / valid", f"{i['frames']} / {i['valid']}",
         f"{l['frames']} / {l['valid']}", f"{s['frames']} / {s['valid']}", ""),
    ]
    lines = [
        f"## modbus: {CLIENTS} clients polling the float block, sonotrackd on the phantom "
        f"at 25 fps ({r['phase_s']:g} s per phase)",
        "",
        f"{where}; each poll is two FC04 reads "
        f"({READS[0][1]} + {READS[1][1]} registers); load average "
        f"{r['loadavg']:.2f} at the start (other work on the machine makes p99 noisy).",
        "",
        f"| measure | no clients | {CLIENTS} x {RATE_HZ:g} Hz | {CLIENTS} back to back | "
        "target |",
        "|---|---|---|---|---|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
