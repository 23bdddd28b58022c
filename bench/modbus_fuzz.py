"""Modbus fuzz: 10^5 hostile frames and 200 connections against ``sonotrackd run`` at 25 fps.

The traffic is ``bench.fuzz_frames.generate`` (seeded): good reads, requests to refuse, writes
to refuse, pipelined and split segments, truncated requests, lying headers, garbage; every
answer is checked. Five slices without clients alternate with five slices of fuzz (2 x 10^4
frames each, 16 connections at a time) while 200 more connections stay open, each reading
``frame_seq`` once a second: side by side in one run, the loop's deadline misses (from the
daemon's feature log: the ``deadline_misses`` counter over the frames of each phase) and
processing time, with and without the network's abuse. Then identity, the float check and 25
frames cross-checked against ``/api/features``, the daemon's log for tracebacks, and the memory
of each process (daemon, Modbus server) before and after.

Daemon pinned to core 0 and this client to core 1 (as a PLC would be on another machine); the
Modbus server process inherits the daemon's core (the default, at nice 19) in the first run
and is moved to core 1 (``modbus.server_cpus``) in the second.
``SONOTRACK_FUZZ_FRAMES`` (default 100000) and ``SONOTRACK_FUZZ_IDLE_S`` (default 20: the idle
time in all) change the load.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import struct
import tempfile
import time
import urllib.request
from collections import Counter
from pathlib import Path

import numpy as np

from bench.daemon_proc import Daemon, fmt, read_feature_log, split_cores, write_config
from bench.fuzz_frames import FuzzResult, generate, run_sessions

FRAMES = int(os.environ.get("SONOTRACK_FUZZ_FRAMES", "100000"))
IDLE_S = float(os.environ.get("SONOTRACK_FUZZ_IDLE_S", "20"))
SLICES = 5
HELD = 200
SEED = 2026
WARMUP_S = 5.0


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                stat = (entry / "stat").read_text()
                if int(stat[stat.rindex(")") + 2 :].split()[1]) == pid:
                    out.append(int(entry.name))
    return out


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _memory(daemon_pid: int) -> dict[str, float]:
    """RSS of the daemon and of the Modbus server (the forkserver's child)."""
    out = {"daemon": _rss_mb(daemon_pid)}
    for child in _children(daemon_pid):
        grand = _children(child)
        if grand:  # the forkserver: its child is the server
            out["modbus server"] = sum(_rss_mb(g) for g in grand)
    return out


async def _hold(port: int, stop: asyncio.Event, served: Counter[str]) -> None:
    """One of the held connections: reads frame_seq once a second until ``stop``."""
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except OSError:
        served["connect failed"] += 1
        return
    tid = 0
    try:
        while not stop.is_set():
            tid = (tid + 1) & 0xFFFF
            writer.write(struct.pack(">HHHBBHH", tid, 0, 6, 1, 4, 20, 2))
            head = await asyncio.wait_for(reader.readexactly(7), 10.0)
            await reader.readexactly(struct.unpack(">H", head[4:6])[0] - 1)
            served["reads"] += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 1.0)
    except (OSError, asyncio.IncompleteReadError, TimeoutError):
        served["dropped"] += 1
    finally:
        writer.close()


async def _fuzz_slice(port: int, sessions: list, held: Counter[str]) -> FuzzResult:
    stop = asyncio.Event()
    holders = [asyncio.create_task(_hold(port, stop, held)) for _ in range(HELD)]
    await asyncio.sleep(1.0)  # the 200 connections open before the fuzz
    res = await run_sessions("127.0.0.1", port, sessions, concurrency=16)
    stop.set()
    await asyncio.gather(*holders)
    return res


def _merge(parts: list[FuzzResult]) -> FuzzResult:
    out = FuzzResult()
    for p in parts:
        out.frames_by_kind += p.frames_by_kind
        out.answers_by_code += p.answers_by_code
        out.sessions += p.sessions
        out.pipelined_segments += p.pipelined_segments
        out.closed_by_server += p.closed_by_server
        out.mismatch_count += p.mismatch_count
        out.mismatches += p.mismatches[: 20 - len(out.mismatches)]
        out.missing += p.missing
    return out


def _loop_stats(recs: list[dict], windows: list[tuple[float, float]]) -> dict:
    misses, frames, procs = 0, 0, []
    for a, b in windows:
        sel = [r for r in recs if a <= r["wall_time_s"] <= b]
        if len(sel) >= 2:
            misses += sel[-1]["deadline_misses"] - sel[0]["deadline_misses"]
            frames += len(sel) - 1
        procs += [r["proc_ms"] for r in sel]
    pct = (lambda q: float(np.percentile(procs, q))) if procs else (lambda q: float("nan"))
    return {"frames": frames, "misses": misses,
            "miss_pct": 100.0 * misses / frames if frames else float("nan"),
            "proc_p50_ms": pct(50), "proc_p99_ms": pct(99)}


def _cross_check(mb_port: int, http_port: int, frames: int = 25, timeout_s: float = 60.0
                 ) -> tuple[int, int, bool, float]:
    """(frames equal in Modbus and /api/features, disagreeing, identity ok, float check)."""
    from pymodbus.client import ModbusTcpClient

    from daemon import registers as rm
    from daemon.features import FEATURE_FIELDS

    c = ModbusTcpClient("127.0.0.1", port=mb_port, timeout=5)
    c.connect()
    ident = rm.decode_block(c.read_input_registers(0, count=16).registers, 0)
    ident_ok = ident["product"] == rm.PRODUCT and ident["map_version"] == rm.MAP_VERSION
    same, differ, seen = 0, 0, set()
    t_end = time.monotonic() + timeout_s
    n = rm.TARGET_BASE + rm.TARGET_STRIDE - rm.STATUS_BASE
    while same + differ < frames and time.monotonic() < t_end:
        m = rm.decode_block(c.read_input_registers(rm.STATUS_BASE, count=n).registers,
                            rm.STATUS_BASE)
        with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/api/features") as resp:
            j = json.loads(resp.read())
        if j["seq"] != m["frame_seq"] or m["frame_seq"] in seen or not m["t0_flags"] & 1:
            continue
        seen.add(m["frame_seq"])
        t0 = next(t for t in j["targets"] if t["target_id"] == 0)
        f32 = [struct.unpack(">f", struct.pack(">f", t0[k]))[0] for k in FEATURE_FIELDS]
        if [m[f"t0_{k}"] for k in FEATURE_FIELDS] == f32:
            same += 1
        else:
            differ += 1
    c.close()
    return same, differ, ident_ok, float(ident["float_check"])


def measure(frames: int = FRAMES, idle_s: float = IDLE_S, server_moved: bool = False) -> dict:
    """One run; with ``server_moved`` the Modbus server process runs on the client's core
    (``modbus.server_cpus``, the README's advice for a two-core cart)."""
    workdir = Path(tempfile.mkdtemp(prefix="mbfuzz", dir="/tmp"))
    daemon_cpu, client_cpu = split_cores()
    moved = server_moved and client_cpu is not None
    cfg = write_config(workdir, (f"[modbus]\nserver_cpus = [{client_cpu}]\n" if moved else "")
                       + '[modbus.tcp]\nhost = "127.0.0.1"\nport = 0\n'
                       f"max_connections = {HELD + 32}\n[http]\nport = 0\n")
    sessions = generate(SEED, frames)
    chunk = -(-len(sessions) // SLICES)
    out: dict = {"pinned": daemon_cpu is not None, "loadavg": os.getloadavg()[0],
                 "server_moved": moved}
    with Daemon(cfg, r"modbus: TCP on 127\.0\.0\.1:(\d+)", daemon_cpu, client_cpu,
                "modbus fuzz") as d:
        http_port = int(_wait_http_port(d.stderr_path))
        time.sleep(WARMUP_S)
        out["memory_before"] = _memory(d.proc.pid)
        idle_w, fuzz_w, parts, held = [], [], [], Counter()
        for k in range(SLICES):
            t0 = time.time()
            time.sleep(idle_s / SLICES)
            idle_w.append((t0, time.time()))
            t0 = time.time()
            parts.append(asyncio.run(_fuzz_slice(
                d.port, sessions[k * chunk : (k + 1) * chunk], held)))
            fuzz_w.append((t0, time.time()))
            out.setdefault("server_rss_mb", []).append(
                _memory(d.proc.pid).get("modbus server", float("nan")))
        out["memory_after"] = _memory(d.proc.pid)
        out["fuzz_s"] = sum(b - a for a, b in fuzz_w)
        out["cross"] = _cross_check(d.port, http_port)
        time.sleep(1.5)  # the feature log flushes every second
        log = d.stderr_path.read_text()
    recs = read_feature_log(workdir / "features")
    shutil.rmtree(workdir, ignore_errors=True)
    out.update(fuzz=_merge(parts), held=held, idle=_loop_stats(recs, idle_w),
               loaded=_loop_stats(recs, fuzz_w), tracebacks=log.count("Traceback"),
               log_lines=log.count("\n"), log_bytes=len(log))
    return out


def _wait_http_port(stderr: Path, timeout_s: float = 30.0) -> str:
    import re

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        m = re.search(r"status page at http://127\.0\.0\.1:(\d+)", stderr.read_text())
        if m:
            return m.group(1)
        time.sleep(0.1)
    raise RuntimeError("modbus fuzz: the status page did not start")


def run() -> str:
    return "\n\n".join(_table(measure(server_moved=moved)) for moved in (False, True))


def _table(r: dict) -> str:
    i, lo, f = r["idle"], r["loaded"], r["fuzz"]
    same, differ, ident_ok, float_check = r["cross"]
    where = ("daemon pinned to core 0, fuzz client to core 1" if r["pinned"]
             else "one core shared by daemon and client")
    rows = [
        ("frames processed", str(i["frames"]), str(lo["frames"])),
        ("deadline misses", f"{i['misses']} ({fmt(i['miss_pct'])} %)",
         f"{lo['misses']} ({fmt(lo['miss_pct'])} %)"),
        ("loop processing p50 / p99 (ms)", f"{fmt(i['proc_p50_ms'])} / {fmt(i['proc_p99_ms'])}",
         f"{fmt(lo['proc_p50_ms'])} / {fmt(lo['proc_p99_ms'])}"),
    ]
    n_frames = sum(f.frames_by_kind.values())
    lines = [
        f"## modbus fuzz: {n_frames} hostile frames and {HELD} held connections, sonotrackd "
        "on the phantom at 25 fps",
        "",
        f"{where}; Modbus server "
        + ("on core 1 (modbus.server_cpus)" if r["server_moved"]
           else "on the daemon's core (the default; nice 19)")
        + f"; {SLICES} idle slices "
        f"alternating with {SLICES} fuzz slices ({r['fuzz_s']:.0f} s of fuzz in all); load "
        f"average {r['loadavg']:.2f} at the start.",
        "",
        "| loop | no clients | fuzz + 200 connections |",
        "|---|---|---|",
        *("| " + " | ".join(row) + " |" for row in rows),
        "",
        "| frames by kind | sent | of which split over segments |",
        "|---|---|---|",
    ]
    kinds: Counter[str] = Counter()
    split: Counter[str] = Counter()
    for k, v in f.frames_by_kind.items():
        base = k.removesuffix(" (split)")
        kinds[base] += v
        split[base] += v if base != k else 0
    lines += [f"| {k} | {v} | {split[k]} |" for k, v in kinds.most_common()]
    lines += ["", "| answers by code | count |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in sorted(f.answers_by_code.items())]
    mb, ma = r["memory_before"], r["memory_after"]
    lines += ["", "| process | RSS before (MB) | RSS after (MB) |", "|---|---|---|"]
    lines += [f"| {p} | {fmt(mb.get(p, float('nan')), 1)} | {fmt(ma.get(p, float('nan')), 1)} |"
              for p in sorted(set(mb) | set(ma))]
    lines += [
        "",
        f"- sessions {f.sessions}, pipelined segments {f.pipelined_segments}, connections "
        f"closed by the server after a lying header {f.closed_by_server}",
        f"- answers not as expected: {f.mismatch_count}; answers missing: {f.missing}"
        + (f" (first: {f.mismatches[0]})" if f.mismatches else ""),
        "- Modbus server RSS after each fuzz slice (MB): "
        + ", ".join(fmt(x, 1) for x in r["server_rss_mb"]),
        f"- held connections: {dict(r['held'])}",
        f"- afterwards: identity {'ok' if ident_ok else '**wrong**'}, float check "
        f"{float_check}, {same} of 25 frames equal to /api/features ({differ} differ)",
        f"- daemon log: {r['log_lines']} lines ({r['log_bytes']} bytes), "
        f"{r['tracebacks']} tracebacks",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
