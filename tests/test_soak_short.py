"""The fault-injected soak's short form (``bench.soak``, about 60 s): the same correctness
assertions as ``make soak``, read back by a real pymodbus client polling every 5 ms while the
faults run (source stalls and hung reads, SIGSTOP of the daemon, acquisitions and releases over
Modbus and the page, good and bad reloads, the feature log's disk filling, a Modbus flood and
a page viewer): no VALID value past its expiry, no processed frame neither logged nor counted
as lost, no bad reload applied. Timing figures are printed, never asserted (the suite passes
with a CPU-bound process on each core).
"""

from __future__ import annotations

import pytest

from bench import faults
from bench.soak import soak

pytestmark = pytest.mark.integration

#: a seed whose 60 s schedule runs every fault kind at least once
SEED = 6
DURATION_S = 60.0


def test_schedule_runs_every_fault_kind_and_is_reproducible() -> None:
    a = faults.make_schedule(DURATION_S, SEED)
    b = faults.make_schedule(DURATION_S, SEED)
    assert [e.describe() for e in a] == [e.describe() for e in b]
    assert {e.kind for e in a} == set(faults.KINDS)
    for e, nxt in zip(a, a[1:], strict=False):  # one fault at a time, each with its recovery
        assert e.at_s + e.duration_s + faults.RECOVERY_S <= nxt.at_s


@pytest.mark.xfail(strict=False, reason=(
    "before the issue-11 fixes; measured on this branch (seed 6, 60 s, 15:44 UTC): 26 of "
    "5,822 VALID polls older than 120 ms when asked (worst 423 ms; stalls 9, hung reads 14, "
    "freezes 3: the Modbus child expires only after modbus.stale_after_s = 0.5 s), 103 "
    "processed frames lost on the full disk with no counter, an empty file on SIGHUP applied "
    "(ports moved)"))
def test_short_soak_meets_the_correctness_targets() -> None:
    lines: list[str] = []
    result = soak(DURATION_S, SEED, say=lines.append)
    print("\n".join(lines))
    print(result.table)
    assert result.figures.frames_logged > 0, result.table
    assert result.failures == [], result.table
