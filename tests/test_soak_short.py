"""The fault-injected soak's short form (``bench.soak``, about 60 s): the same correctness
assertions as ``make soak``, read back by a real pymodbus client polling every 5 ms while the
faults run (source stalls and hung reads, SIGSTOP of the daemon, acquisitions and releases over
Modbus and the page, good and bad reloads, the feature log's disk filling, a Modbus flood and
a page viewer): no VALID value past its expiry, every processed frame logged or counted as lost
(exactly: the stop record's life-long count of lost frame lines), no corrupt line, no bad
reload applied. Timing figures are printed, never asserted (the suite passes
with a CPU-bound process on each core).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# the soak is the bench's own code (bench/ is not an installed package)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import faults  # noqa: E402
from bench.soak import soak  # noqa: E402

#: a seed whose 60 s schedule runs every fault kind at least once
SEED = 6
DURATION_S = 60.0


@pytest.mark.unit
def test_schedule_runs_every_fault_kind_and_is_reproducible() -> None:
    a = faults.make_schedule(DURATION_S, SEED)
    b = faults.make_schedule(DURATION_S, SEED)
    assert [e.describe() for e in a] == [e.describe() for e in b]
    assert {e.kind for e in a} == set(faults.KINDS)
    for e, nxt in zip(a, a[1:], strict=False):  # one fault at a time, each with its recovery
        assert e.at_s + e.duration_s + faults.RECOVERY_S <= nxt.at_s


@pytest.mark.integration
def test_short_soak_meets_the_correctness_targets() -> None:
    lines: list[str] = []
    result = soak(DURATION_S, SEED, say=lines.append)
    print("\n".join(lines))
    print(result.table)
    assert result.figures.frames_logged > 0, result.table
    assert result.failures == [], result.table


# ------------------------------------------------------------------ the figures, on made data
def _episode(kind: str, t_start: float, t_end: float) -> faults.Episode:
    e = faults.Episode(kind, 0.0, t_end - t_start)
    e.t_start, e.t_end = t_start, t_end
    return e


@pytest.mark.unit
def test_valid_past_expiry_is_judged_at_the_request_and_the_age_at_the_answer() -> None:
    from bench.soak_analysis import Attributor, Figures, age_ms, poll_figures

    assert age_ms(10.0, 9880) == 120.0
    assert age_ms(1.0, (1 << 32) - 50) == 1050.0  # capture_time_ms wrapped since
    attr = Attributor([_episode("freeze", 100.0, 101.0)])
    valid, stale = 1 << 3, 1 << 5
    cap_ms = 100_000  # captured at t = 100.0 s
    samples = [  # (t_req, t_resp, ok, flags, capture_ms, seq, t0_flags, checksum, age)
        (100.119, 100.130, 1, valid, cap_ms, 1, 1, 0, -1),  # asked in time: not past expiry
        (100.200, 100.201, 1, valid, cap_ms, 1, 1, 0, -1),  # asked at 200 ms: past expiry
        (100.300, 100.301, 1, stale, cap_ms, 1, 0, 0, -1),  # not VALID: no age counted
        (100.400, 100.401, 0, 0, 0, 0, 0, 0, -1),  # failed poll
        (200.000, 200.010, 1, valid, 199_990, 2, 1, 0, -1),  # outside every episode
    ]
    figs = Figures()
    poll_figures(samples, attr, 120.0, figs)
    k = figs.kinds["freeze"]
    assert (k.polls, k.polls_failed, k.valid_polls, k.past_expiry) == (4, 1, 2, 1)
    assert k.worst_valid_age_ms == 201.0 and k.worst_past_expiry_ms == 200.0
    assert figs.kinds["none"].worst_valid_age_ms == 20.0 and not figs.kinds["none"].past_expiry


@pytest.mark.unit
def test_loop_stall_ignores_gaps_left_by_lost_log_lines_and_misses_go_to_their_fault() -> None:
    from bench.soak_analysis import Attributor, Figures, frame_records, loop_figures

    def rec(seq: int, t: float, misses: int = 0, dropped: int = 0) -> dict:
        return {"seq": seq, "t_capture_s": t - 0.01, "t_publish_s": t, "proc_ms": 5.0,
                "deadline_misses": misses, "dropped_frames": dropped}

    records = [rec(0, 10.00), rec(1, 10.04), rec(1, 10.04) | {"proc_ms": 0.0},  # a heartbeat
               rec(2, 10.20, misses=1),  # the loop stalled 120 ms inside the reload
               rec(6, 10.36, misses=1, dropped=1),  # seq 3..5: one dropped, two lines lost
               rec(7, 10.40, misses=1, dropped=1)]
    frames = frame_records(records + [records[1]])  # a line written twice counts once
    assert [r["seq"] for r in frames] == [0, 1, 2, 6, 7]
    figs = Figures()
    loop_figures(frames, Attributor([_episode("reload_good", 10.1, 10.2)]), 0.04, figs)
    k = figs.kinds["reload_good"]
    assert abs(k.worst_stall_ms - 120.0) < 1e-6  # the gap 2 -> 6 is the log's, not the loop's
    assert (k.deadline_misses, k.dropped_frames) == (1, 1)
    assert (figs.deadline_misses, figs.dropped_frames, figs.frames_logged) == (1, 1, 5)


@pytest.mark.unit
def test_processed_frames_from_the_stop_record_else_from_seq_and_drops() -> None:
    from bench.soak_analysis import processed_frames

    frames = [{"seq": s, "t_capture_s": float(s), "dropped_frames": d}
              for s, d in ((10, 0), (11, 0), (15, 2))]
    assert processed_frames(frames, frames) == (4, "estimated from seq and drops (no stop record)")
    assert processed_frames([*frames, {"event": "stop", "frames": 9}], frames)[0] == 9


@pytest.mark.unit
def test_the_age_at_the_client_socket_puts_the_clients_own_delay_apart() -> None:
    from bench.soak_analysis import Attributor, Figures, poll_figures

    valid = 1 << 3
    cap_ms = 100_000  # captured at t = 100.0 s
    samples = [  # ..., age register, t_arrived (the kernel's stamp of the answer)
        # read at 100 ms, left the server at 101 ms, decoded by a starved client at 190 ms
        (100.095, 100.190, 1, valid, cap_ms, 1, 1, 0, 100, 100.101),
        (100.050, 100.060, 1, valid, cap_ms, 1, 1, 0, 52, 100.056),  # no delay to speak of
        (100.070, 100.080, 1, valid, cap_ms, 1, 1, 0, 75, 0.0),  # no stamp: not counted
    ]
    figs = Figures()
    poll_figures(samples, Attributor([]), 120.0, figs)
    k = figs.kinds["none"]
    assert k.worst_valid_age_ms == 190.0  # what the client decoded
    assert k.worst_valid_age_sent_ms == 101.0  # when it reached the client's socket
    assert k.past_expiry == 0  # asked at 95 ms: in time
    assert [round(d) for d in figs.client_delays_ms] == [89, 4]
    assert [round(d) for d in figs.server_delays_ms] == [1, 4]
