"""The fault-injected soak: ``sonotrackd run`` on the phantom at 25 fps, faults on a schedule.

``make soak`` (``SOAK_S`` seconds, default 1800; ``SOAK_SEED`` the schedule's seed, default 11;
``SOAK_KEEP=1`` keeps the working folder) or ``python -m bench soak`` (``SONOTRACK_SOAK_S``,
default 60). The daemon runs as a real process (``bench.soak_daemon``: the code path of
``sonotrackd run`` plus a stall hook on the phantom's reads) with Modbus TCP and the page on
free loopback ports and the feature log on a tmpfs of its own (8 MB; where mounting is refused
the disk-full fault is reported as not available). On two or more cores it is pinned to core 0,
a busy loop to core 1, and this process, the poller and the flood clients share core 1.

Throughout, a separate process (``bench.soak_poller``) polls the status block every 5 ms, as a
PLC would. The faults (``bench.faults``) run one at a time on a seeded schedule printed first.
The table: frames, deadline misses (those inside freezes apart), dropped frames, per fault kind
the worst age of a VALID value the client read (age = client's time - ``capture_time_ms``;
target <= 3 periods) and the worst loop stall (target < 1 period for acquisitions and reloads),
feature-log completeness (every processed frame logged or counted as lost: exactly, with the
stop record's life-long ``log_frame_lines_lost_total``, else bounded by
``sonotrack_feature_log_lost_lines_total`` read 3 s before the end), the RSS growth of the main
process and of the Modbus child. Correctness failures (a VALID value past its expiry, a
processed frame neither logged nor counted or counted twice, a corrupt log line, a bad reload
applied, the daemon dying) are listed under the table and make
``python -m bench.soak`` exit 1. What this version of the daemon does not offer (the age
register, the lost-lines counter) is reported as "not available", never a failure to run.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from bench import faults
from bench.faults import Episode
from bench.soak_analysis import (
    FEATURES_VALID,
    Figures,
    analyse,
    frame_records,
    kinds_in_order,
    processed_frames,
)

REPO = Path(__file__).resolve().parents[1]
FPS = 25.0
PERIOD_S = 1.0 / FPS
STALE_PERIODS = 3
EXPIRY_MS = STALE_PERIODS * PERIOD_S * 1e3
LOST_METRIC = "sonotrack_feature_log_lost_lines_total"
#: below this share of VALID polls outside the faults the soak measured nothing (no target)
MIN_VALID_SHARE = 0.2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pin(cpu: int | None):  # noqa: ANN202
    return (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None


def _source_accepts(key: str) -> bool:
    """Whether this version's ``[source]`` has ``key`` (``allow_simulated`` on a later one)."""
    try:
        from daemon.config import source_model

        return key in source_model().model_fields
    except Exception:  # noqa: BLE001 - an older or newer layout: leave the key out
        return False


@dataclass
class Setup:
    workdir: Path
    log_dir: Path
    modbus_port: int
    http_port: int
    variant: dict = field(default_factory=lambda: {
        "modbus": 0.5, "http": 10.0, "feature_log": "every_second", "tracking": 0.5})

    def text(self) -> str:
        v = self.variant
        extra = "allow_simulated = true\n" if _source_accepts("allow_simulated") else ""
        return (
            f'[source]\nkind = "phantom"\n{extra}[source.phantom]\nsequence = "lateral"\n'
            f"realtime = true\n[loop]\nfps = {FPS}\nstale_periods = {STALE_PERIODS}\n"
            f"[tracking]\nmin_quality = {v['tracking']}\n"
            f'[feature_log]\ndirectory = "{self.log_dir}"\nmax_bytes = 1000000\nbackups = 2\n'
            f'flush = "{v["feature_log"]}"\n'
            f"[modbus]\nstale_after_s = {v['modbus']}\n"
            f'[modbus.tcp]\nhost = "127.0.0.1"\nport = {self.modbus_port}\n'
            f'[http]\nhost = "127.0.0.1"\nport = {self.http_port}\nstream_fps = {v["http"]}\n'
        )

    def toggle(self, section: str) -> None:
        """A valid change of one section (back and forth between two values)."""
        flips = {"modbus": (0.5, 0.45), "http": (10.0, 9.0),
                 "feature_log": ("every_second", "every_frame"), "tracking": (0.5, 0.49)}
        a, b = flips[section]
        self.variant[section] = b if self.variant[section] == a else a

    def bad_text(self, kind: str) -> str:
        if kind == "syntax":
            return self.text().replace("[loop]", "[loop", 1)
        if kind == "invalid":
            return self.text().replace(f"fps = {FPS}", "fps = -5.0", 1)
        return ""  # empty


class LogTailer(threading.Thread):
    """Reads every feature log file under ``dirs`` as it grows, rotations included (an open
    file is read to its end after it was renamed or removed), so nothing is missed however
    small ``max_bytes`` and ``backups`` are."""

    def __init__(self, dirs: list[Path]) -> None:
        super().__init__(daemon=True)
        self.dirs = dirs
        self.records: list[dict] = []
        self.corrupt_lines = 0
        self.halt = threading.Event()
        self._open: dict[tuple[int, int], tuple] = {}  # (dev, ino) -> [fh, partial]
        self._lock = threading.Lock()

    def poll(self) -> None:
        with self._lock:
            present = set()
            for d in self.dirs:
                for p in sorted(d.glob("features.jsonl*")) if d.is_dir() else []:
                    try:
                        st = p.stat()
                    except OSError:
                        continue
                    key = (st.st_dev, st.st_ino)
                    present.add(key)
                    if key not in self._open:
                        with contextlib.suppress(OSError):
                            self._open[key] = [open(p, "rb"), b""]  # noqa: SIM115
            for key, slot in list(self._open.items()):
                fh = slot[0]
                data = fh.read()
                if data:
                    lines = (slot[1] + data).split(b"\n")
                    slot[1] = lines.pop()
                    for line in lines:
                        self._parse(line)
                if key not in present:
                    fh.close()
                    del self._open[key]

    def _parse(self, line: bytes) -> None:
        if not line.strip():
            return
        try:
            self.records.append(json.loads(line))
        except ValueError:
            self.corrupt_lines += 1

    def run(self) -> None:
        while not self.halt.wait(0.25):
            self.poll()

    def finish(self) -> None:
        self.halt.set()
        self.join(5)
        self.poll()
        with self._lock:
            for fh, rest in self._open.values():
                if rest:
                    self._parse(rest)
                fh.close()
            self._open.clear()


def _rss_kb(pid: int | None) -> int | None:
    if pid is None:
        return None
    try:
        m = re.search(r"VmRSS:\s+(\d+)", Path(f"/proc/{pid}/status").read_text())
    except OSError:
        return None
    return int(m.group(1)) if m else None


def _listener_pid(port: int) -> int | None:
    """The process holding the listening TCP socket on ``port`` (the Modbus child)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(table).read_text().splitlines()[1:]:
                parts = line.split()
                if parts[3] == "0A" and int(parts[1].rsplit(":", 1)[1], 16) == port:
                    inodes.add(parts[9])
    if not inodes:
        return None
    for pid in filter(str.isdigit, os.listdir("/proc")):
        with contextlib.suppress(OSError):
            for fd in os.listdir(f"/proc/{pid}/fd"):
                with contextlib.suppress(OSError):
                    link = os.readlink(f"/proc/{pid}/fd/{fd}")
                    if link.startswith("socket:[") and link[8:-1] in inodes:
                        return int(pid)
    return None


class RssSampler(threading.Thread):
    """RSS of the main process and of the Modbus child every 2 s (the child found by port)."""

    def __init__(self, main_pid: int, modbus_port: int) -> None:
        super().__init__(daemon=True)
        self.main_pid, self.port = main_pid, modbus_port
        self.halt = threading.Event()
        self.main: list[tuple[float, int]] = []
        self.child: list[tuple[float, int, int]] = []

    def sample(self) -> None:
        now = time.monotonic()
        m = _rss_kb(self.main_pid)
        if m is not None:
            self.main.append((now, m))
        pid = _listener_pid(self.port)
        c = _rss_kb(pid)
        if pid is not None and c is not None:
            self.child.append((now, pid, c))

    def run(self) -> None:
        while not self.halt.wait(2.0):
            self.sample()


def _metrics(http_port: int) -> dict[str, float]:
    body = faults.page_get(http_port, "/metrics")
    out: dict[str, float] = {}
    for line in (body or b"").decode(errors="replace").splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, _, value = line.rpartition(" ")
        with contextlib.suppress(ValueError):
            out[name.strip()] = float(value)
    return out


class Soak:
    """One soak run: start everything, run the schedule, stop, collect."""

    def __init__(self, duration_s: float, seed: int, say=print) -> None:  # noqa: ANN001
        self.duration_s, self.seed, self.say = duration_s, seed, say
        self.workdir = Path(tempfile.mkdtemp(prefix="soak", dir="/tmp"))
        self.disk = faults.DiskFiller(self.workdir / "logfs")
        self.disk_ok = self.disk.mount()
        log_dir = (self.workdir / "logfs" / "features") if self.disk_ok else (
            self.workdir / "features")
        self.setup = Setup(self.workdir, log_dir, _free_port(), _free_port())
        self.cfg = self.workdir / "soak.toml"
        self.gate = str(self.workdir / "gate")
        self.failures: list[str] = []
        self.notes: list[str] = []
        self.reseeds: list[Episode] = []
        self.reloads = {"good": 0, "good_applied": 0, "bad": 0, "bad_refused": 0}
        self.lost_counter: float | None = None
        self.frames_metric: float | None = None

    # ------------------------------------------------------------------ processes
    def start(self) -> None:
        cores = sorted(os.sched_getaffinity(0))
        self.daemon_cpu, self.other_cpu = (cores[0], cores[1]) if len(cores) >= 2 else (None,
                                                                                         None)
        self._old_affinity = os.sched_getaffinity(0)
        self.cfg.write_text(self.setup.text())
        env = {**os.environ, "PYTHONPATH": str(REPO), "OPENCV_NUM_THREADS": "1",
               faults_gate_env(): self.gate}
        for var in ("NOTIFY_SOCKET", "JOURNAL_STREAM", "INVOCATION_ID", "WATCHDOG_USEC"):
            env.pop(var, None)
        self.hog = subprocess.Popen([sys.executable, "-c", "while True: pass"],
                                    preexec_fn=_pin(self.other_cpu))  # noqa: PLW1509
        with open(self.workdir / "stderr", "w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "bench.soak_daemon", "run", "--config", str(self.cfg)],
                cwd=self.workdir, env=env, stdout=subprocess.DEVNULL, stderr=err,
                preexec_fn=_pin(self.daemon_cpu),  # noqa: PLW1509
            )
        if self.other_cpu is not None:
            os.sched_setaffinity(0, {self.other_cpu})
        self._wait_ready()
        self.poller = subprocess.Popen(
            [sys.executable, "-m", "bench.soak_poller", str(self.setup.modbus_port),
             str(self.workdir / "polls.bin")], cwd=REPO, env={**env, "PYTHONPATH": str(REPO)})
        self.tailer = LogTailer([self.setup.log_dir, self.workdir / "out" / "features"])
        self.tailer.start()
        self.rss = RssSampler(self.proc.pid, self.setup.modbus_port)
        self.rss.start()
        self.commands = faults.ModbusCommands(self.setup.modbus_port)

    def _wait_ready(self, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.proc.poll() is None:
            body = faults.page_get(self.setup.http_port, "/api/features", 1.0)
            if body and body.strip() not in (b"null", b""):
                with contextlib.suppress(OSError), socket.create_connection(
                        ("127.0.0.1", self.setup.modbus_port), timeout=1.0):
                    return
            time.sleep(0.2)
        stderr = (self.workdir / "stderr").read_text()[-3000:]
        raise RuntimeError(f"soak: the daemon did not come up (exit {self.proc.poll()}):\n"
                           f"{stderr}")

    def stop(self) -> int | None:
        rc = None
        with contextlib.suppress(Exception):
            os.kill(self.proc.pid, signal.SIGCONT)
        for p in (getattr(self, "poller", None),):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(10)
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                rc = self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                rc = self.proc.wait()
        else:
            rc = self.proc.returncode
        self.hog.kill()
        self.hog.wait()
        for t in ("tailer", "rss"):
            th = getattr(self, t, None)
            if th is not None:
                if t == "tailer":
                    th.finish()
                else:
                    th.halt.set()
        if hasattr(self, "commands"):
            self.commands.close()
        os.sched_setaffinity(0, self._old_affinity)
        return rc

    def cleanup(self, keep: bool) -> None:
        self.disk.unmount()
        if keep:
            self.say(f"soak: kept {self.workdir}")
        else:
            shutil.rmtree(self.workdir, ignore_errors=True)

    # ------------------------------------------------------------------ episodes
    def run_schedule(self, schedule: list[Episode]) -> None:
        t0 = time.monotonic()
        next_note = t0 + 60.0
        for e in schedule:
            wait_s = t0 + e.at_s - time.monotonic()
            if wait_s > 0:
                time.sleep(wait_s)
            if self.proc.poll() is not None:
                self.failures.append(f"the daemon exited ({self.proc.returncode}) during the "
                                     f"soak, before the {e.kind} at {e.at_s:.1f} s")
                return
            self._keep_tracking()
            if time.monotonic() - t0 + e.duration_s > self.duration_s - faults.TAIL_S:
                break  # re-seeds made the schedule late: the quiet tail stays quiet
            e.t_start = time.monotonic()
            try:
                self.episode(e)
            finally:
                e.t_end = time.monotonic()
            if time.monotonic() >= next_note:
                next_note += 60.0
                print(f"soak: {time.monotonic() - t0:.0f} s of {self.duration_s:.0f} s",
                      file=sys.stderr, flush=True)
        wait_s = t0 + self.duration_s - 3.0 - time.monotonic()
        if wait_s > 0:
            time.sleep(wait_s)
        m = _metrics(self.setup.http_port)  # the quiet tail: nothing is being lost now
        self.lost_counter = m.get(LOST_METRIC, m.get(LOST_METRIC.removesuffix("_total")))
        self.frames_metric = m.get("sonotrack_frames_total")
        time.sleep(max(t0 + self.duration_s - time.monotonic(), 0.0))

    def _valid_now(self) -> bool:
        try:
            r = self.commands._call(lambda c: c.read_input_registers(16, count=1))
        except Exception:  # noqa: BLE001 - a restarting server is not a valid answer
            return False
        return not r.isError() and bool(r.registers[0] & FEATURES_VALID)

    def _keep_tracking(self) -> None:
        """A fault may leave no target tracked (lost after a freeze, released): then the
        operator seeds it again, as an ``acquire`` episode of its own (so that what it costs
        is put down to acquisitions), before the next fault."""
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            if self._valid_now():
                return
            time.sleep(0.1)
        e = Episode("acquire", -1.0, 0.0, {"steps": ["modbus:acquire"], "reseed": True})
        e.t_start = time.monotonic()
        e.actions.append((e.t_start, "modbus:acquire", self._step("modbus:acquire")))
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not self._valid_now():
            time.sleep(0.1)
        e.t_end = time.monotonic()
        e.duration_s = round(e.t_end - e.t_start, 2)
        self.reseeds.append(e)
        time.sleep(faults.RECOVERY_S + 0.2)

    def episode(self, e: Episode) -> None:
        k = e.kind
        if k in ("stall", "hang"):
            faults.gate_send(self.gate, k, e.params["seconds"])
            time.sleep(e.params["seconds"])
        elif k == "freeze":
            for i, b in enumerate(e.params["bursts"]):
                if i:
                    time.sleep(0.5)
                faults.freeze(self.proc.pid, b)
        elif k == "acquire":
            for i, step in enumerate(e.params["steps"]):
                if i:
                    time.sleep(1.2)
                e.actions.append((time.monotonic(), step, self._step(step)))
            time.sleep(1.2)
        elif k in ("reload_good", "reload_bad"):
            self._reload(e)
        elif k == "disk_full":
            if not self.disk_ok:
                e.actions.append((time.monotonic(), "fill", "not available"))
                time.sleep(e.params["seconds"])
                return
            n = self.disk.fill()
            e.actions.append((time.monotonic(), "fill", f"{n} bytes"))
            time.sleep(e.params["seconds"])
            self.disk.empty()
        elif k in ("flood", "viewer"):
            th = (faults.Flood(self.setup.modbus_port) if k == "flood"
                  else faults.Viewer(self.setup.http_port))
            th.start()
            time.sleep(e.params["seconds"])
            th.halt.set()
            th.join(5)
            what = (f"{th.requests} requests, {th.failed} failed" if k == "flood"
                    else f"{th.bytes} bytes {th.error}".strip())
            e.actions.append((time.monotonic(), k, what))

    def _step(self, step: str) -> str:
        from daemon.drivers.phantom.sequences import sequence_length, sequence_truth

        transport, what = step.split(":")
        try:
            if what == "release":
                return (self.commands.release(0) if transport == "modbus" else
                        faults.page_post(self.setup.http_port, "/api/release", {"target_id": 0}))
            r = self.commands._call(lambda c: c.read_input_registers(20, count=2))
            seq = (r.registers[0] << 16) | r.registers[1]
            truth = sequence_truth("lateral", (seq + 1) % sequence_length("lateral"))[0]
            if transport == "modbus":
                return self.commands.acquire(truth.cx_px, truth.cy_px, 0)
            return faults.page_post(self.setup.http_port, "/api/acquire",
                                    {"x_px": truth.cx_px, "y_px": truth.cy_px, "target_id": 0})
        except Exception as err:  # noqa: BLE001 - an outcome of the step
            return f"error {type(err).__name__}: {err}"

    def _reload(self, e: Episode) -> None:
        before = self.commands.checksum()
        if e.kind == "reload_good":
            self.setup.toggle(e.params["section"])
            self.cfg.write_text(self.setup.text())
        else:
            self.cfg.write_text(self.setup.bad_text(e.params["file"]))
        t = time.monotonic()
        os.kill(self.proc.pid, signal.SIGHUP)
        time.sleep(1.5)
        after = self.commands.checksum()
        if e.kind == "reload_good":
            self.reloads["good"] += 1
            applied = after is not None and after != before
            self.reloads["good_applied"] += int(applied)
            e.actions.append((t, f"good {e.params['section']}",
                              "applied" if applied else f"checksum {before} -> {after}"))
        else:
            self.cfg.write_text(self.setup.text())
            self.reloads["bad"] += 1
            refused = after is not None and after == before
            self.reloads["bad_refused"] += int(refused)
            outcome = "refused" if refused else (
                "the Modbus port stopped answering" if after is None
                else f"applied: checksum {before:08x} -> {after:08x}")
            e.actions.append((t, f"bad {e.params['file']}", outcome))
            if not refused:
                self.failures.append(f"bad reload ({e.params['file']} file) at "
                                     f"{e.at_s:.1f} s not refused: {outcome}")
                self._restore(before)
        time.sleep(max(e.duration_s - 1.5, 0.0))

    def _restore(self, checksum: int | None) -> None:
        """After a bad file was applied: the good one again, so the soak can go on."""
        self.cfg.write_text(self.setup.text())
        os.kill(self.proc.pid, signal.SIGHUP)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and self.commands.checksum() is None:
            time.sleep(0.2)


def faults_gate_env() -> str:
    from bench.soak_daemon import GATE_ENV

    return GATE_ENV


@dataclass
class SoakResult:
    table: str
    failures: list[str]
    figures: Figures


def _fmt(x: float | None, nd: int = 0) -> str:
    return "-" if x is None or x != x else f"{x:.{nd}f}"


def _spread(xs: list[float]) -> str:
    """median / p99 / worst of ``xs`` (ms), or "not available"."""
    if not xs:
        return "not available"
    v = sorted(xs)
    return (f"{v[len(v) // 2]:.1f} / {v[min(int(len(v) * 0.99), len(v) - 1)]:.1f} / "
            f"{v[-1]:.1f}")


def _rss_line(series: list, name: str, skip_s: float = 10.0) -> str:
    if not series:
        return f"| RSS {name} | not available | |"
    t_first = series[0][0] + skip_s
    base = next((s for s in series if s[0] >= t_first), series[0])
    last = series[-1]
    pids = len({s[1] for s in series}) if len(series[0]) == 3 else 1
    span_s = last[0] - base[0]
    grow_mb = (last[-1] - base[-1]) / 1024.0
    rate = f", {grow_mb * 3600.0 / span_s:+.1f} MB/h" if span_s >= 600 else ""
    extra = f"; {pids} processes (restarted by reloads)" if pids > 1 else ""
    return (f"| RSS {name}, {skip_s:g} s after start -> end (MB) | {base[-1] / 1024:.1f} -> "
            f"{last[-1] / 1024:.1f} ({grow_mb:+.1f}{rate}){extra} | |")


def flag_lines(samples: list[tuple], schedule: list[Episode]) -> list[str]:
    """Whether the status bits of a later version show: SIMULATED on the phantom (every poll),
    LOG_FAILED while the feature log's disk is full ("not available" where the map has none)."""
    from daemon.features import StatusFlags

    out = []
    ok = [x for x in samples if x[2]]
    sim = getattr(StatusFlags, "SIMULATED", None)
    out.append("SIMULATED bit on the phantom: " + (
        "not available" if sim is None else
        f"{sum(1 for x in ok if x[3] & int(sim))} of {len(ok)} answered polls"))
    failed = getattr(StatusFlags, "LOG_FAILED", None)
    full = [(e.t_start, e.t_end + faults.RECOVERY_S) for e in schedule
            if e.kind == "disk_full" and e.t_start > 0]
    if failed is None:
        out.append("LOG_FAILED bit while the disk is full: not available")
    else:
        seen = sum(1 for a, b in full if any(a <= x[1] <= b and x[3] & int(failed) for x in ok))
        out.append(f"LOG_FAILED bit while the disk is full: seen in {seen} of {len(full)} "
                   "disk-full episodes")
    return out


def report(s: Soak, schedule: list[Episode], samples: list[tuple], rc: int | None) -> SoakResult:
    from bench.soak_poller import age_field

    recs = s.tailer.records
    planned = schedule
    schedule = schedule + s.reseeds
    figs = analyse(samples, recs, schedule, PERIOD_S, EXPIRY_MS)
    frames = frame_records(recs)
    processed, how = processed_frames(recs, frames)
    lost = s.lost_counter
    missing = max(processed - figs.frames_logged, 0)
    life = [r for r in recs if r.get("event") == "stop" and "log_frame_lines_lost_total" in r]
    if life:  # exact: the daemon's life-long count of lost frame lines, taken at its stop
        lost_frames: int | None = int(life[-1]["log_frame_lines_lost_total"])
        uncounted = abs(processed - figs.frames_logged - lost_frames)
        lost_how = "processed frames' lines lost, the stop record's life-long count"
    else:  # an older daemon: every lost line, sampled 3 s before the end (a bound)
        lost_frames = None
        uncounted = max(missing - int(lost or 0), 0)
        lost_how = f"lost lines counted ({LOST_METRIC})"
    freeze_misses = figs.kinds.get("freeze").deadline_misses if "freeze" in figs.kinds else 0
    stall_drops = sum(figs.kinds[k].dropped_frames for k in ("stall", "hang", "freeze")
                      if k in figs.kinds)
    valid = sum(k.valid_polls for k in figs.kinds.values())
    past = sum(k.past_expiry for k in figs.kinds.values())
    worst_age = max((k.worst_valid_age_ms for k in figs.kinds.values()
                     if k.worst_valid_age_ms == k.worst_valid_age_ms), default=float("nan"))
    worst_sent = max((k.worst_valid_age_sent_ms for k in figs.kinds.values()
                      if k.worst_valid_age_sent_ms == k.worst_valid_age_sent_ms),
                     default=float("nan"))
    polls = sum(k.polls for k in figs.kinds.values())
    failed_polls = sum(k.polls_failed for k in figs.kinds.values())
    acq_stall = max((figs.kinds[k].worst_stall_ms for k in ("acquire", "reload_good",
                                                            "reload_bad")
                     if k in figs.kinds and figs.kinds[k].worst_stall_ms
                     == figs.kinds[k].worst_stall_ms), default=float("nan"))
    steps = [a for e in schedule if e.kind == "acquire" for a in e.actions]
    cmd_all = len(steps)
    cmd_ok = sum(1 for a in steps if a[2] in ("ok", "200", "202"))
    lines = [
        f"## soak: sonotrackd run, phantom 'lateral' at {FPS:g} fps, {s.duration_s:g} s, "
        f"seed {s.seed}",
        "",
        f"Setup: {'daemon on core 0, a busy loop, this harness and the poller on core 1' if s.daemon_cpu is not None else 'one core shared by all'}; "  # noqa: E501
        f"feature log on {'its own 8 MB tmpfs' if s.disk_ok else 'a plain folder (disk-full not available: ' + s.disk.why_not + ')'}; "  # noqa: E501
        f"expiry {STALE_PERIODS} periods = {EXPIRY_MS:.0f} ms; "
        f"{sum(1 for e in planned if e.t_start > 0)} of {len(planned)} planned episodes run, "
        f"and {len(s.reseeds)} re-seeds. "
        "Stalls and hangs: a hook on the phantom's reads (bench.soak_daemon).",
        "",
        "| measure | value | target |",
        "|---|---|---|",
        f"| frames processed (logged) | {processed} ({figs.frames_logged}) | |",
        f"| deadline misses: all / inside freezes / the rest | {figs.deadline_misses} / "
        f"{freeze_misses} / {figs.deadline_misses - freeze_misses} | rest 0 |",
        f"| dropped frames: all / inside stalls, hangs, freezes | {figs.dropped_frames} / "
        f"{stall_drops} | |",
        f"| client polls (failed) / VALID; rate | {polls} ({failed_polls}) / {valid}; "
        f"{polls / max(s.duration_s, 1e-9):.0f} Hz | 200 Hz |",
        f"| worst age of a VALID value read (ms) | {_fmt(worst_age)} | <= {EXPIRY_MS:.0f} |",
        f"| worst age of a VALID value when the answer reached the client's socket (ms; the "
        f"kernel's receive stamp, the client's own scheduling apart) | "
        f"{_fmt(worst_sent) if figs.client_delays_ms else 'not available'} | "
        f"<= {EXPIRY_MS:.0f} |",
        f"| the client's own delay, answer at its socket to decoded (ms): median / p99 / worst "
        f"| {_spread(figs.client_delays_ms)} | |",
        f"| the server's delay, its read (age register) to the answer at the client's socket "
        f"(ms): median / p99 / worst | {_spread(figs.server_delays_ms)} | |",
        f"| VALID polls past expiry | {past} | 0 |",
        f"| age register (worst while VALID, ms) | "
        f"{_fmt(figs.age_register_worst_ms) if age_field() is not None else 'not available'} "
        f"| <= {EXPIRY_MS:.0f} |",
        f"| worst loop stall by an acquisition or reload (ms) | {_fmt(acq_stall)} | "
        f"< {PERIOD_S * 1e3:.0f} |",
        f"| reloads: good applied / bad refused | {s.reloads['good_applied']}/"
        f"{s.reloads['good']} / {s.reloads['bad_refused']}/{s.reloads['bad']} | all |",
        f"| commands answered / sent (Modbus, page); of them re-seeds after a fault lost "
        f"the target | {cmd_ok} / {cmd_all}; {len(s.reseeds)} | all |",
        f"| feature log: processed - logged = missing ({how}) | {processed} - "
        f"{figs.frames_logged} = {missing} | |",
        f"| feature log: lost lines counted ({LOST_METRIC}, 3 s before the end) | "
        f"{'not available' if lost is None else int(lost)} | >= missing |",
        f"| feature log: {lost_how} | "
        f"{lost_frames if lost_frames is not None else 'not available'} | = missing |",
        f"| feature log: processed frames neither logged nor counted (or counted twice) | "
        f"{uncounted} | 0 |",
        f"| feature log: corrupt lines | {s.tailer.corrupt_lines} | 0 |",
        _rss_line(s.rss.main, "main"),
        _rss_line(s.rss.child, "Modbus child"),
        "",
        "Per fault kind (samples and frames up to 1 s after each episode count as its own; "
        "the loop stall is the longest gap between two published frames less one period, "
        "in a stall, hang or freeze the fault itself):",
        "",
        "| fault | episodes | polls (failed) | VALID polls | worst VALID age ms (at the "
        "client's socket) | past expiry | deadline misses | dropped | worst loop stall ms |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for kind in kinds_in_order(figs, faults.KINDS):
        k = figs.kinds[kind]
        lines.append(f"| {kind} | {k.episodes} | {k.polls} ({k.polls_failed}) | "
                     f"{k.valid_polls} | {_fmt(k.worst_valid_age_ms)} "
                     f"({_fmt(k.worst_valid_age_sent_ms)}) | {k.past_expiry} | "
                     f"{k.deadline_misses} | {k.dropped_frames} | {_fmt(k.worst_stall_ms)} |")
    lines += ["", *flag_lines(samples, schedule)]
    failures = list(s.failures)
    if rc not in (0, None):
        failures.append(f"the daemon's exit status was {rc}")
    if past:
        worst = max(k.worst_past_expiry_ms for k in figs.kinds.values() if k.past_expiry)
        kinds = ", ".join(f"{n} {k.past_expiry}" for n, k in figs.kinds.items() if k.past_expiry)
        failures.append(f"VALID past expiry: {past} of {valid} VALID polls older than "
                        f"{EXPIRY_MS:.0f} ms when asked (worst {worst:.0f} ms; {kinds})")
    if uncounted:
        failures.append(f"feature log: {uncounted} processed frames neither logged nor counted "
                        f"as lost, or counted twice (lost frame lines "
                        f"{'not available' if lost_frames is None else lost_frames}, lost-lines "
                        f"counter {'not available' if lost is None else int(lost)})")
    if s.tailer.corrupt_lines:
        failures.append(f"feature log: {s.tailer.corrupt_lines} corrupt lines (cut or mixed)")
    if figs.frames_logged == 0:
        failures.append("no frame was logged")
    calm = figs.kinds.get("none")
    calm_ok = calm.polls - calm.polls_failed if calm is not None else 0
    if calm is None or calm.valid_polls < MIN_VALID_SHARE * calm_ok:
        failures.append(f"no target tracked: {calm.valid_polls if calm else 0} of {calm_ok} "
                        "polls outside the faults were VALID (the soak measured nothing)")
    idle = [n for n, k in figs.kinds.items() if k.episodes and not k.valid_polls]
    if idle:
        lines += ["", "No VALID value was served during: " + ", ".join(idle)
                  + " (no age measured there)."]
    lines += ["", "Correctness: " + ("all targets met" if not failures else "FAILED")]
    lines += [f"- {f}" for f in failures]
    return SoakResult("\n".join(lines), failures, figs)


def soak(duration_s: float, seed: int = 11, keep: bool = False, say=print) -> SoakResult:  # noqa: ANN001
    """Run the whole soak; the table and the correctness failures."""
    import logging

    from bench.soak_poller import read_samples

    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # refused connections are counted

    schedule = faults.make_schedule(duration_s, seed)
    s = Soak(duration_s, seed, say)
    say(f"soak: {duration_s:g} s, seed {seed}, {len(schedule)} episodes; working folder "
        f"{s.workdir}; feature log {s.setup.log_dir}"
        + ("" if s.disk_ok else f" (tmpfs refused: {s.disk.why_not})"))
    say("schedule (offset from start, kind, length, parameters):")
    for e in schedule:
        say("  " + e.describe())
    rc = None
    try:
        s.start()
        s.run_schedule(schedule)
    finally:
        rc = s.stop()
        samples = read_samples(s.workdir / "polls.bin") if (s.workdir / "polls.bin").exists() \
            else []
        try:
            result = report(s, schedule, samples, rc)
        finally:
            if keep:
                (s.workdir / "episodes.txt").write_text("\n".join(
                    f"{e.describe()}  start {e.t_start:.3f} end {e.t_end:.3f} {e.actions}"
                    for e in schedule))
            s.cleanup(keep)
    return result


def run() -> str:
    """``python -m bench soak``: the table (``SONOTRACK_SOAK_S``, default 60 s)."""
    duration_s = float(os.environ.get("SONOTRACK_SOAK_S", "60"))
    return soak(duration_s, say=lambda m: print(m, file=sys.stderr)).table


def main() -> int:
    duration_s = float(os.environ.get("SOAK_S") or 1800)
    seed = int(os.environ.get("SOAK_SEED") or 11)
    result = soak(duration_s, seed, keep=bool(os.environ.get("SOAK_KEEP")))
    print(result.table, flush=True)
    return 1 if result.failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
