"""What reads and writes of the register map mean (daemon/registers/writes.py), without a server:
refusals and their exception codes, the command a write carries, partial writes of a field."""

from __future__ import annotations

import math

import pytest

from daemon import commands as cmds
from daemon import registers as rm
from daemon.features import SERVO_FIELDS

A = rm.BY_NAME
PROFILES = ("deep", "default", "shallow")


class Store:
    """Holding registers as a server keeps them: every writable field at its initial value."""

    def __init__(self, word_order: str = "ABCD") -> None:
        self.word_order = word_order
        self.regs: dict[int, int] = {}
        for f in rm.WRITE_FIELDS:
            self.put(f.name, f.initial)

    def put(self, name: str, value: float) -> None:
        f = A[name]
        for i, r in enumerate(rm.encode_value(f, value, self.word_order)):
            self.regs[f.address + i] = r

    def __call__(self, address: int) -> int:
        return self.regs.get(address, 0)

    def write(self, fc: int, address: int, values: list[int], **kw: object) -> rm.WriteDecision:
        d = rm.decide_write(fc, address, values, self, word_order=self.word_order,
                            profiles=PROFILES, **kw)  # type: ignore[arg-type]
        if d.refusal is None:
            for i, v in enumerate(values):
                self.regs[address + i] = v
        return d


def regs(name: str, value: float, word_order: str = "ABCD") -> list[int]:
    return rm.encode_value(A[name], value, word_order)


def test_reads_are_limited_to_the_protocols_count() -> None:
    assert rm.check_read(0) == rm.Refusal.ILLEGAL_VALUE
    assert rm.check_read(1) is None and rm.check_read(rm.MAX_READ_COUNT) is None
    assert rm.check_read(rm.MAX_READ_COUNT + 1) == rm.Refusal.ILLEGAL_VALUE


@pytest.mark.parametrize(
    ("fc", "address", "values", "kw", "want"),
    [
        (5, 1000, [1], {}, rm.Refusal.ILLEGAL_FUNCTION),
        (6, 1000, [int(rm.Command.PAUSE)], {"read_only": True}, rm.Refusal.ILLEGAL_ADDRESS),
        (6, 0, [1], {}, rm.Refusal.ILLEGAL_ADDRESS),  # the read-only mirror
        (6, 1014, [1], {}, rm.Refusal.ILLEGAL_ADDRESS),  # after the command block
        (16, 1013, [0, 0], {}, rm.Refusal.ILLEGAL_ADDRESS),  # runs past the block
        (6, 1000, [max(rm.Command) + 1], {}, rm.Refusal.ILLEGAL_VALUE),  # unknown command
        (6, 1001, [rm.MAX_TARGETS], {}, rm.Refusal.ILLEGAL_VALUE),  # no such slot
        (16, 1002, regs("cmd_x_px", math.nan), {}, rm.Refusal.ILLEGAL_VALUE),
        (16, 1002, regs("cmd_x_px", rm.MAX_IMAGE_PX + 1), {}, rm.Refusal.ILLEGAL_VALUE),
        (16, 1010, regs("cmd_theta_deg", -180.5), {}, rm.Refusal.ILLEGAL_VALUE),
    ],
)
def test_refusals(fc: int, address: int, values: list[int], kw: dict, want: rm.Refusal) -> None:
    store = Store()
    before = dict(store.regs)
    d = store.write(fc, address, values, **kw)
    assert d.refusal == want and d.command is None
    assert store.regs == before  # nothing stored


def test_a_command_with_its_arguments_in_one_write() -> None:
    store = Store()
    values = [int(rm.Command.ACQUIRE_SEED), 2, *regs("cmd_x_px", 123.5), *regs("cmd_y_px", 77.25)]
    d = store.write(16, 1000, values)
    assert d == rm.WriteDecision(None, cmds.AcquireSeed(123.5, 77.25, target_id=2),
                                 int(rm.Command.ACQUIRE_SEED), 0)  # cmd_id as stored


def test_arguments_first_then_the_code_alone() -> None:
    store = Store("CDAB")
    args = [*regs("cmd_x_px", 10.0, "CDAB"), *regs("cmd_y_px", 20.0, "CDAB"),
            *regs("cmd_a_px", 8.0, "CDAB"), *regs("cmd_b_px", 4.0, "CDAB"),
            *regs("cmd_theta_deg", -30.0, "CDAB")]
    d = store.write(16, 1002, args)
    assert d.refusal is None and d.command is None and d.command_code is None  # no cmd_code
    d = store.write(6, 1000, [int(rm.Command.ACQUIRE_ELLIPSE)])
    assert d.command == cmds.AcquireEllipse(10.0, 20.0, 8.0, 4.0, -30.0, target_id=None)


def test_an_ellipse_without_area_or_a_profile_that_does_not_exist_is_refused() -> None:
    store = Store()
    assert store.write(6, 1000, [int(rm.Command.ACQUIRE_ELLIPSE)]).refusal == \
        rm.Refusal.ILLEGAL_VALUE  # a = b = 0
    store.put("cmd_profile", len(PROFILES))
    assert store.write(6, 1000, [int(rm.Command.SELECT_PROFILE)]).refusal == \
        rm.Refusal.ILLEGAL_VALUE
    store.put("cmd_profile", 2)
    assert store.write(6, 1000, [int(rm.Command.SELECT_PROFILE)]).command == \
        cmds.SelectProfile("shallow")


def test_none_counts_as_a_command_without_effect() -> None:
    d = Store().write(6, 1000, [int(rm.Command.NONE)])
    assert d.refusal is None and d.command is None and d.command_code == 0


def test_release_any_target_means_all() -> None:
    d = Store().write(16, 1000, [int(rm.Command.RELEASE), rm.ANY_TARGET])
    assert d.command == cmds.Release(target_id=None)


def test_a_float_written_in_two_halves_is_judged_whole() -> None:
    store = Store()
    hi, lo = regs("cmd_theta_deg", 45.0)
    assert store.write(6, A["cmd_theta_deg"].address, [hi]).refusal is None  # 45.0's high word
    assert store.write(6, A["cmd_theta_deg"].address + 1, [lo]).refusal is None
    bad_hi, _ = regs("cmd_theta_deg", 1.0e6)
    d = store.write(6, A["cmd_theta_deg"].address, [bad_hi])  # with the stored low word
    assert d.refusal == rm.Refusal.ILLEGAL_VALUE


def test_desired_values_go_out_with_their_mask() -> None:
    store = Store()
    n = 1
    base = rm.DESIRED_BASE + n * rm.DESIRED_STRIDE
    values = [*regs(f"t{n}_desired_area_mm2", 50.0), *regs(f"t{n}_desired_cx_mm", 20.0),
              *regs(f"t{n}_desired_cy_mm", 30.0), *regs(f"t{n}_desired_theta_mm_deg", 5.0),
              0b0011]
    d = store.write(16, base, values)
    assert d.command == cmds.SetDesired(n, ((SERVO_FIELDS[0], 50.0), (SERVO_FIELDS[1], 20.0)))
    assert d.command_code is None  # not a command word
    d = store.write(6, base + 2 * len(SERVO_FIELDS), [0])  # mask 0 clears them
    assert d.command == cmds.SetDesired(n, ())
    assert store.write(6, base + 2 * len(SERVO_FIELDS), [1 << len(SERVO_FIELDS)]).refusal == \
        rm.Refusal.ILLEGAL_VALUE


# --------------------------------------------------------------------------- the handshake
S = rm.CommandState
F = cmds.Failure


def test_the_command_id_written_with_the_code_or_before_it_is_the_handshakes_id() -> None:
    store = Store()
    d = store.write(16, 1000, [int(rm.Command.PAUSE)] + [0] * 12 + [41])  # 1000..1013
    assert (d.command, d.command_code, d.command_id) == (cmds.Pause(), 4, 41)
    assert store.write(6, A["cmd_id"].address, [42]).command_code is None  # the id alone
    d = store.write(6, 1000, [int(rm.Command.RESUME)])
    assert (d.command, d.command_id) == (cmds.Resume(), 42)
    # a refused command leaves the stored id and starts nothing
    d = store.write(16, 1000, [99] + [0] * 12 + [43])
    assert d.refusal == rm.Refusal.ILLEGAL_VALUE and d.command_id is None
    assert store(A["cmd_id"].address) == 42


def test_selected_profiles_are_numbered_by_their_ids() -> None:
    store = Store()
    by_id = {3: "depth_75mm", 7: "depth_130mm"}
    for number, want in ((3, "depth_75mm"), (7, "depth_130mm"), (0, None), (4, None)):
        store.put("cmd_profile", number)
        d = rm.decide_write(6, 1000, [int(rm.Command.SELECT_PROFILE)], store, profiles=by_id)
        if want is None:
            assert d.refusal == rm.Refusal.ILLEGAL_VALUE and d.command is None
        else:
            assert d.refusal is None and d.command == cmds.SelectProfile(want)


def test_handshake_executing_then_done_or_failed_with_its_reason() -> None:
    hs = rm.Handshake()
    assert hs.registers() == (0, 0, S.IDLE, 0)
    hs.start(41, int(rm.Command.ACQUIRE_SEED), ticket=5)
    assert hs.registers() == (41, 1, S.EXECUTING, 0)
    assert hs.finish(5, cmds.Outcome(False, F.NOT_FOUND, "no region")) is True
    assert hs.registers() == (41, 1, S.FAILED, F.NOT_FOUND)
    # the next command clears the reason at once
    hs.start(42, int(rm.Command.PAUSE), ticket=6)
    assert hs.registers() == (42, 4, S.EXECUTING, 0)
    assert hs.finish(6, cmds.DONE) is True
    assert hs.registers() == (42, 4, S.DONE, 0)
    # a second report of the same ticket changes nothing
    assert hs.finish(6, cmds.Outcome(False, F.ERROR)) is False
    assert hs.registers() == (42, 4, S.DONE, 0)


def test_a_late_report_of_an_earlier_command_changes_nothing() -> None:
    hs = rm.Handshake()
    hs.start(1, int(rm.Command.ACQUIRE_SEED), ticket=10)
    hs.start(2, int(rm.Command.RELEASE), ticket=11)  # before the acquisition's report
    assert hs.finish(10, cmds.Outcome(False, F.NOT_FOUND)) is False
    assert hs.registers() == (2, 3, S.EXECUTING, 0)
    assert hs.finish(11, cmds.DONE) and hs.registers() == (2, 3, S.DONE, 0)


def test_a_report_that_overtakes_its_start_is_kept_for_it() -> None:
    hs = rm.Handshake()
    assert hs.finish(3, cmds.Outcome(False, F.WRONG_STATE)) is False  # came first
    hs.start(9, int(rm.Command.STOP_RECORDING), ticket=3)
    assert hs.registers() == (9, 8, S.FAILED, F.WRONG_STATE)
    for t in range(100, 100 + 3 * rm.handshake.EARLY_REPORTS):  # never-started: bounded
        hs.finish(t, cmds.DONE)
    assert len(hs._early) <= rm.handshake.EARLY_REPORTS


def test_none_is_done_at_once_and_a_failure_without_a_reason_is_error() -> None:
    assert rm.started(7, int(rm.Command.NONE), None).registers() == (7, 0, S.DONE, 0)
    st = rm.started(None, int(rm.Command.PAUSE), 1)  # no id (a coil): 0
    assert st.registers() == (0, 4, S.EXECUTING, 0)
    assert rm.finished(st, 1, cmds.Outcome(False)).registers() == (0, 4, S.FAILED, F.ERROR)


def test_every_failure_reason_is_documented_in_the_map() -> None:
    assert set(A["cmd_reason"].values) == {int(f) for f in F}
    assert set(A["cmd_state"].values) == {int(s) for s in S}
