"""What the registers mean when a client reads or writes them: the semantics of the map.

Pure functions of the request and the registers stored, so they are tested without a server:
``check_read`` (the application protocol's count limit), ``decide_write`` (a write into the
holding registers: refused with an exception code, or accepted with the command it carries),
``decode_command`` (the command block's registers -> a ``daemon.commands`` command).

Refusals, in the order checked: a function code that is not a write -> 01; read-only mode, or
an address outside the writable runs (the read-only mirror, unmapped addresses) -> 02; a value
out of range or not finite, an unknown command, a profile number with no profile -> 03. A full
command queue (06) is for the server to say: it is known only once the command is submitted.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from daemon import commands as cmds
from daemon.features import SERVO_FIELDS
from daemon.registers.codec import decode_value
from daemon.registers.table import (
    ANY_TARGET,
    FIELDS,
    MAX_READ_COUNT,
    MAX_TARGETS,
    WRITE_FIELDS,
    Command,
    Field,
    RegType,
    Table,
    fields_overlapping,
    holding_ranges,
)

#: function codes that write holding registers (06 single, 16 multiple)
WRITE_FUNCTION_CODES: tuple[int, ...] = (6, 16)


class Refusal(IntEnum):
    """Modbus exception codes a request is refused with (the map's "Exceptions" table)."""

    ILLEGAL_FUNCTION = 0x01
    ILLEGAL_ADDRESS = 0x02
    ILLEGAL_VALUE = 0x03
    DEVICE_BUSY = 0x06


@dataclass(frozen=True, slots=True)
class WriteDecision:
    """The outcome of one write request.

    ``refusal`` set: refuse with it and store nothing. Otherwise store the values, submit
    ``command`` (if any) and, when ``command_code`` is not None (``cmd_code`` was written,
    NONE included), count it as an accepted command of that code and start the handshake
    with ``command_id`` (``cmd_id`` as written with it or stored; ``handshake.started``).
    """

    refusal: Refusal | None = None
    command: cmds.Command | None = None
    command_code: int | None = None
    command_id: int | None = None


def check_read(count: int) -> Refusal | None:
    """FC03/FC04: at most MAX_READ_COUNT registers (pymodbus itself does not check it)."""
    return None if 1 <= count <= MAX_READ_COUNT else Refusal.ILLEGAL_VALUE


def value_in_range(f: Field, value: Any) -> bool:
    """Whether a written value is acceptable for a writable field."""
    if f.type == RegType.FLOAT32 and not math.isfinite(value):
        return False
    if value in f.also:
        return True
    if f.minimum is not None and value < f.minimum:
        return False
    return not (f.maximum is not None and value > f.maximum)


def decide_write(
    function_code: int,
    address: int,
    values: Sequence[int],
    stored: Callable[[int], int],
    *,
    word_order: str = "ABCD",
    read_only: bool = False,
    profiles: Mapping[int, str] | Sequence[str] = (),
) -> WriteDecision:
    """Check a write of ``values`` at ``address``; ``stored(a)`` is register ``a`` as stored.

    A field the write covers only in part is judged with its other registers as stored, so a
    PLC may write a float's two registers in two requests. ``profiles``: profile number ->
    name (``table.profile_table``; a plain list of names is numbered by position).
    """
    if function_code not in WRITE_FUNCTION_CODES:
        return WriteDecision(Refusal.ILLEGAL_FUNCTION)
    if read_only:
        return WriteDecision(Refusal.ILLEGAL_ADDRESS)
    end = address + len(values)
    if not any(lo <= address and end <= hi for lo, hi in holding_ranges()):
        return WriteDecision(Refusal.ILLEGAL_ADDRESS)
    touched = fields_overlapping(Table.HOLDING, address, len(values))

    def merged(f: Field) -> Any:
        regs = [values[a - address] if address <= a < end else stored(a)
                for a in range(f.address, f.end)]
        return decode_value(f, regs, word_order)

    if not all(value_in_range(f, merged(f)) for f in touched):
        return WriteDecision(Refusal.ILLEGAL_VALUE)
    command: cmds.Command | None = None
    code: int | None = None
    cmd_id: int | None = None
    if any(f.name == "cmd_code" for f in touched):
        args = {f.name: merged(f) for f in FIELDS if f.group == "command"}
        code = int(args["cmd_code"])
        cmd_id = int(args["cmd_id"])
        built = decode_command(args, profiles)
        if built is False:
            return WriteDecision(Refusal.ILLEGAL_VALUE)
        command = built or None
    for n in sorted({f.target for f in touched
                     if f.group.startswith("desired") and f.target is not None}):
        vals = {f.name: merged(f) for f in WRITE_FIELDS if f.group == f"desired {n}"}
        mask = int(vals[f"t{n}_desired_mask"])
        pairs = tuple((s, float(vals[f"t{n}_desired_{s}"])) for i, s in enumerate(SERVO_FIELDS)
                      if mask & (1 << i))
        command = cmds.SetDesired(target_id=n, values=pairs)
    return WriteDecision(None, command, code, cmd_id)


def _by_number(profiles: Mapping[int, str] | Sequence[str]) -> Mapping[int, str]:
    return profiles if isinstance(profiles, Mapping) else dict(enumerate(profiles))


def decode_command(a: dict[str, Any], profiles: Mapping[int, str] | Sequence[str] = ()
                   ) -> cmds.Command | None | bool:
    """The command the command block's values describe (``a``: field name -> value).

    None for NONE (accepted, no effect); False when not acceptable (unknown code, a target
    slot outside the map, an ellipse without area, a profile number with no profile).
    ``profiles``: number -> name, as for ``decide_write``.
    """
    try:
        code = Command(int(a["cmd_code"]))
    except ValueError:
        return False
    target = int(a["cmd_target"])
    if target != ANY_TARGET and not 0 <= target < MAX_TARGETS:
        return False
    tid = None if target == ANY_TARGET else target
    if code == Command.NONE:
        return None
    if code == Command.ACQUIRE_SEED:
        return cmds.AcquireSeed(x_px=a["cmd_x_px"], y_px=a["cmd_y_px"], target_id=tid)
    if code == Command.ACQUIRE_ELLIPSE:
        if a["cmd_a_px"] <= 0 or a["cmd_b_px"] <= 0:
            return False
        return cmds.AcquireEllipse(cx_px=a["cmd_x_px"], cy_px=a["cmd_y_px"],
                                   a_px=a["cmd_a_px"], b_px=a["cmd_b_px"],
                                   theta_deg=a["cmd_theta_deg"], target_id=tid)
    if code == Command.RELEASE:
        return cmds.Release(target_id=tid)
    if code == Command.PAUSE:
        return cmds.Pause()
    if code == Command.RESUME:
        return cmds.Resume()
    if code == Command.SELECT_PROFILE:
        name = _by_number(profiles).get(int(a["cmd_profile"]))
        if name is None:
            return False
        return cmds.SelectProfile(name=name)
    if code == Command.START_RECORDING:
        return cmds.StartRecording()
    if code in (Command.SERVO_ENABLE, Command.SERVO_DISABLE):
        return cmds.SetServo(code == Command.SERVO_ENABLE)
    return cmds.StopRecording()
