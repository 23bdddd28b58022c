"""The bit map: discrete inputs (FC02) and coils (FC01, FC05, FC15), as data and pure functions.

PLCs test bits more easily than they mask words, so the status bits are served as discrete
inputs too, and the commands that take no argument as coils:

- discrete inputs (read-only) are computed from the encoded read block of one frame
  (``codec.encode_read_block``), the same registers a register read returns, so one read of
  bits never mixes two frames and always agrees with ``status_flags`` / ``t<n>_flags`` read
  at the same time: ``DISCRETE_INPUTS`` (address -> the register and bit it mirrors),
  ``discrete_inputs(block)``;
- coils are command triggers: writing ON (FC05 0xFF00, or a 1 in FC15) executes the command,
  writing OFF does nothing, and they read back OFF (like a self-clearing trigger bit). One
  write carries at most one command: an FC15 that sets two coils is refused with 03.
  ``COILS`` (address -> command), ``decide_coil_write(...)`` (the same ``WriteDecision`` as
  ``writes.decide_write``: refusal, or the command and its code for ``last_command``).

Addresses are zero-based protocol addresses.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from daemon import commands as cmds
from daemon.features import StatusFlags
from daemon.registers.table import (
    BY_NAME,
    MAX_TARGETS,
    SERVO_FLAG_VALID,
    TARGET_FLAG_DESIRED_SET,
    TARGET_FLAG_VALID,
    Command,
)
from daemon.registers.writes import Refusal, WriteDecision

#: function codes of the bit map (read coils, read discrete inputs, write coil(s))
BIT_FUNCTION_CODES: tuple[int, ...] = (1, 2, 5, 15)

DI_STATUS_BASE = 0  #: discrete input 0 + b: bit b of status_flags
DI_VALID_BASE = 16  #: discrete input 16 + n: VALID of target n
DI_DESIRED_BASE = 32  #: discrete input 32 + n: DESIRED_SET of target n
DI_SERVO_VALID = 48  #: discrete input 48: VALID of the servo command (servo_flags bit 0)
assert MAX_TARGETS <= 16


@dataclass(frozen=True, slots=True)
class DiscreteInput:
    """One discrete input: ``bit`` of the read-block register ``register`` (a field name)."""

    address: int
    name: str
    register: str
    bit: int
    description: str


@dataclass(frozen=True, slots=True)
class Coil:
    """One coil: writing ON submits ``command`` (``code``: its ``last_command`` code)."""

    address: int
    name: str
    code: Command
    command: cmds.Command
    description: str


def _discrete_inputs() -> tuple[DiscreteInput, ...]:
    out = []
    for flag in StatusFlags:
        b = flag.bit_length() - 1
        meaning = BY_NAME["status_flags"].bits.get(b, "").partition(": ")[2]
        out.append(DiscreteInput(DI_STATUS_BASE + b, str(flag.name), "status_flags", b,
                                 meaning or f"status_flags bit {b}"))
    for n in range(MAX_TARGETS):
        out.append(DiscreteInput(DI_VALID_BASE + n, f"T{n}_VALID", f"t{n}_flags",
                                 TARGET_FLAG_VALID.bit_length() - 1,
                                 f"target {n}: its values are valid (t{n}_flags bit 0)"))
        out.append(DiscreteInput(DI_DESIRED_BASE + n, f"T{n}_DESIRED_SET", f"t{n}_flags",
                                 TARGET_FLAG_DESIRED_SET.bit_length() - 1,
                                 f"target {n}: desired features s* are set (t{n}_flags bit 1)"))
    out.append(DiscreteInput(DI_SERVO_VALID, "SERVO_VALID", "servo_flags",
                             SERVO_FLAG_VALID.bit_length() - 1,
                             "the servo velocity is valid (servo_flags bit 0)"))
    return tuple(sorted(out, key=lambda d: d.address))


DISCRETE_INPUTS: tuple[DiscreteInput, ...] = _discrete_inputs()
#: discrete inputs 0 .. DISCRETE_INPUT_COUNT-1 are readable (unassigned ones read 0)
DISCRETE_INPUT_COUNT = DI_SERVO_VALID + 16

COILS: tuple[Coil, ...] = (
    Coil(0, "PAUSE", Command.PAUSE, cmds.Pause(), "pause tracking (as cmd_code 4)"),
    Coil(1, "RESUME", Command.RESUME, cmds.Resume(), "resume tracking (as cmd_code 5)"),
    Coil(2, "RELEASE_ALL", Command.RELEASE, cmds.Release(None),
         "release every target (as cmd_code 3 with cmd_target 65535)"),
    Coil(3, "START_RECORDING", Command.START_RECORDING, cmds.StartRecording(),
         "start recording frames (as cmd_code 7)"),
    Coil(4, "STOP_RECORDING", Command.STOP_RECORDING, cmds.StopRecording(),
         "stop recording frames (as cmd_code 8)"),
    Coil(5, "SERVO_ENABLE", Command.SERVO_ENABLE, cmds.SetServo(True),
         "enable the servo law (as cmd_code 9)"),
    Coil(6, "SERVO_DISABLE", Command.SERVO_DISABLE, cmds.SetServo(False),
         "disable the servo law (as cmd_code 10)"),
)
#: coils 0 .. COIL_COUNT-1 are addressable (reads give OFF; writes of unassigned ones: 02)
COIL_COUNT = 16

_DI_SOURCES: list[tuple[int, int, int]] = [
    (d.address, BY_NAME[d.register].address, 1 << d.bit) for d in DISCRETE_INPUTS
]


def discrete_inputs(block: Sequence[int]) -> list[bool]:
    """Every discrete input (0 .. DISCRETE_INPUT_COUNT-1) from one encoded read block."""
    out = [False] * DISCRETE_INPUT_COUNT
    for address, register, mask in _DI_SOURCES:
        out[address] = bool(block[register] & mask)
    return out


def check_bit_read(address: int, count: int, size: int) -> Refusal | None:
    """FC01/FC02: 1..2000 bits (else 03) inside the ``size`` bits served (else 02)."""
    if not 1 <= count <= 2000:
        return Refusal.ILLEGAL_VALUE
    return None if address + count <= size else Refusal.ILLEGAL_ADDRESS


def decide_coil_write(address: int, values: Sequence[int], *, read_only: bool = False
                      ) -> WriteDecision:
    """A write of coils (FC05: one value; FC15: several): refused, or the command it carries.

    Read-only mode and addresses outside the assigned coils -> 02; ON in two coils at once -> 03;
    all OFF -> accepted, nothing to do (no command counted).
    """
    if read_only:
        return WriteDecision(Refusal.ILLEGAL_ADDRESS)
    by_address = {c.address: c for c in COILS}
    if not values or any(a not in by_address for a in range(address, address + len(values))):
        return WriteDecision(Refusal.ILLEGAL_ADDRESS)
    on = [by_address[address + i] for i, v in enumerate(values) if v]
    if len(on) > 1:
        return WriteDecision(Refusal.ILLEGAL_VALUE)
    if not on:
        return WriteDecision()
    return WriteDecision(None, on[0].command, int(on[0].code))


def markdown() -> str:
    """The bit map as Markdown (for ``docs/registers.md``)."""
    lines = [
        "## Discrete inputs (FC02)",
        "",
        "Read-only bits mirroring `status_flags`, every target's `t<n>_flags` and "
        "`servo_flags`' VALID, taken from the "
        "same frame as the registers (one read never mixes two frames). Unassigned inputs "
        f"below {DISCRETE_INPUT_COUNT} read 0.",
        "",
        "| input | name | mirrors | meaning |",
        "|---|---|---|---|",
    ]
    lines += [f"| {d.address} | {d.name} | {d.register} bit {d.bit} | {d.description} |"
              for d in DISCRETE_INPUTS]
    lines += [
        "",
        "## Coils (FC01, FC05, FC15)",
        "",
        "Command triggers: write ON (FC05 0xFF00) to execute, OFF does nothing; they read back "
        "OFF. A write with two coils ON is refused (03); `commands_accepted` and "
        "`last_command` count coil commands like `cmd_code` writes; a full command queue "
        "answers 06; read-only mode refuses every write (02).",
        "",
        "| coil | name | command |",
        "|---|---|---|",
    ]
    lines += [f"| {c.address} | {c.name} | {c.description} |" for c in COILS]
    return "\n".join(lines) + "\n"
