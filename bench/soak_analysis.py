"""The soak's figures, as pure functions of what it collected (no clocks, no processes).

Inputs: the poller's samples (``bench.soak_poller.SAMPLE`` tuples), the feature log's records
(frame records and events, as parsed), the episodes that ran (``bench.faults.Episode`` with
their real start and end times). Every sample and record is put down to the episode whose window
(start to end + ``RECOVERY_S``) holds its time, or to ``none`` (no fault running).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

from bench.faults import RECOVERY_S, Episode

FEATURES_VALID = 1 << 3
NONE = "none"


@dataclass
class KindStats:
    episodes: int = 0
    polls: int = 0
    polls_failed: int = 0
    valid_polls: int = 0
    worst_valid_age_ms: float = float("nan")
    past_expiry: int = 0
    worst_past_expiry_ms: float = float("nan")
    #: the worst age of a VALID value when the answer reached the client's socket (the kernel's
    #: receive stamp: the server's write on loopback), before the client's own scheduling delay
    worst_valid_age_sent_ms: float = float("nan")
    deadline_misses: int = 0
    dropped_frames: int = 0
    worst_stall_ms: float = float("nan")


@dataclass
class Figures:
    kinds: dict[str, KindStats] = field(default_factory=dict)
    frames_logged: int = 0
    deadline_misses: int = 0
    dropped_frames: int = 0
    age_register_worst_ms: float = float("nan")
    #: ms from the answer reaching the client's socket to the client having decoded it (the
    #: client's own scheduling), every answered poll
    client_delays_ms: list[float] = field(default_factory=list)
    #: ms from the server's read (the age register) to the answer reaching the client's socket
    server_delays_ms: list[float] = field(default_factory=list)


def _nanmax(a: float, b: float) -> float:
    if a != a:
        return b
    if b != b:
        return a
    return max(a, b)


class Attributor:
    """Which episode kind a monotonic time falls in (episodes never overlap)."""

    def __init__(self, episodes: list[Episode]) -> None:
        self.windows = sorted((e.t_start, e.t_end + RECOVERY_S, e.kind) for e in episodes
                              if e.t_start > 0)
        self._i = 0

    def kind(self, t: float) -> str:
        # samples come in time order mostly; a bisect keeps it correct when they do not
        import bisect

        i = bisect.bisect_right(self.windows, (t, float("inf"), "")) - 1
        if i >= 0 and self.windows[i][0] <= t <= self.windows[i][1]:
            return self.windows[i][2]
        return NONE


def age_ms(t_s: float, capture_ms: int) -> float:
    """Age of a value captured at ``capture_ms`` (uint32 monotonic ms) at monotonic ``t_s``."""
    d = (int(t_s * 1000.0) - int(capture_ms)) % (1 << 32)
    return float(d - (1 << 32) if d >= (1 << 31) else d)


def poll_figures(samples: list[tuple], attr: Attributor, expiry_ms: float,
                 out: Figures) -> None:
    """VALID ages seen by the client, per kind. A VALID answer whose value was already older
    than ``expiry_ms`` when the request was sent is past its expiry for certain (it was
    served later still); the worst age is taken at the answer (what the PLC acts on)."""
    for sample in samples:
        t_req, t_resp, ok, flags, cap_ms, _seq, _t0f, _cks, age_reg = sample[:9]
        t_arr = float(sample[9]) if len(sample) > 9 else 0.0  # an older poller: no stamp
        k = out.kinds.setdefault(attr.kind(t_resp), KindStats())
        k.polls += 1
        if not ok:
            k.polls_failed += 1
            continue
        if t_arr > 0:
            out.client_delays_ms.append((t_resp - t_arr) * 1e3)
        if not flags & FEATURES_VALID:
            continue
        if t_arr > 0 and age_reg >= 0:  # (VALID: the block holds data, the age is real)
            out.server_delays_ms.append(age_ms(t_arr, cap_ms) - age_reg)
        k.valid_polls += 1
        k.worst_valid_age_ms = _nanmax(k.worst_valid_age_ms, age_ms(t_resp, cap_ms))
        if t_arr > 0:
            k.worst_valid_age_sent_ms = _nanmax(k.worst_valid_age_sent_ms, age_ms(t_arr, cap_ms))
        if age_reg >= 0:
            out.age_register_worst_ms = _nanmax(out.age_register_worst_ms, float(age_reg))
        at_req = age_ms(t_req, cap_ms)
        if at_req > expiry_ms + 1.0:  # capture_time_ms is whole ms
            k.past_expiry += 1
            k.worst_past_expiry_ms = _nanmax(k.worst_past_expiry_ms, at_req)


def frame_records(records: list[dict]) -> list[dict]:
    """Processed frames (not heartbeats or events), once each, in publication order."""
    seen: set[float] = set()
    out = []
    for r in records:
        if "seq" not in r or not r.get("proc_ms", 0) > 0:
            continue
        key = round(float(r["t_capture_s"]), 6)
        if key in seen:
            continue
        seen.add(key)
        out.append(r)
    return sorted(out, key=lambda r: r["t_publish_s"])


def loop_figures(frames: list[dict], attr: Attributor, period_s: float, out: Figures) -> None:
    """Deadline misses and drops put down to the kind of their frame's publication; the
    worst loop stall: the longest gap between two published frames less one period, where
    no processed frame is missing from the log between them (else the gap is the log's)."""
    out.frames_logged = len(frames)
    for a, b in zip(frames, frames[1:], strict=False):
        k = out.kinds.setdefault(attr.kind(b["t_publish_s"]), KindStats())
        misses = int(b["deadline_misses"]) - int(a["deadline_misses"])
        drops = int(b["dropped_frames"]) - int(a["dropped_frames"])
        if misses >= 0 and drops >= 0:  # a reload that replaced the source may reset nothing
            k.deadline_misses += misses
            k.dropped_frames += drops
        if int(b["seq"]) - int(a["seq"]) == 1 + drops:
            gap_ms = (float(b["t_publish_s"]) - float(a["t_publish_s"]) - period_s) * 1e3
            k.worst_stall_ms = _nanmax(k.worst_stall_ms, max(gap_ms, 0.0))
    if frames:
        out.deadline_misses = int(frames[-1]["deadline_misses"])
        out.dropped_frames = int(frames[-1]["dropped_frames"])


def processed_frames(records: list[dict], frames: list[dict]) -> tuple[int, str]:
    """Frames the loop processed: the stop record's count, else an estimate from the logged
    frames' sequence numbers and drop counters (a lower bound when a reload reset them)."""
    stops = [r for r in records if r.get("event") == "stop" and "frames" in r]
    if stops:
        return int(stops[-1]["frames"]), "the stop record"
    if not frames:
        return 0, "no frame logged"
    by_seq = sorted(frames, key=lambda r: r["t_capture_s"])
    n = 0
    run = [by_seq[0]]
    for r in by_seq[1:]:
        if r["seq"] < run[-1]["seq"]:  # the source was replaced: a new count
            n += _span(run)
            run = []
        run.append(r)
    return n + _span(run), "estimated from seq and drops (no stop record)"


def _span(run: list[dict]) -> int:
    a, b = run[0], run[-1]
    return int(b["seq"]) - int(a["seq"]) + 1 - (int(b["dropped_frames"]) - int(a["dropped_frames"]))


def analyse(samples: list[tuple], records: list[dict], episodes: list[Episode],
            period_s: float, expiry_ms: float) -> Figures:
    attr = Attributor(episodes)
    out = Figures()
    for e in episodes:
        if e.t_start > 0:
            out.kinds.setdefault(e.kind, KindStats()).episodes += 1
    poll_figures(samples, attr, expiry_ms, out)
    loop_figures(frame_records(records), attr, period_s, out)
    return out


def kinds_in_order(figs: Figures, order: tuple[str, ...]) -> list[str]:
    present = defaultdict(bool, {k: True for k in figs.kinds})
    return [k for k in (NONE, *order) if present[k]]
