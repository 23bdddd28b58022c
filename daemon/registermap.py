"""``sonotrackd registers``: the Modbus register map for the PLC programmer.

Everything printed here comes from ``daemon.registers.FIELDS``: a table (default), ``--json``
(machine-readable) or ``--markdown`` (the text of docs/registers.md; regenerate it with
``python -m daemon.registermap --markdown > docs/registers.md``).
"""

from __future__ import annotations

import argparse
import json
import sys

from daemon import registers as rm
from daemon.features import (
    SERVO_FIELDS,
    FeatureVector,
    StatusFlags,
    TargetFeatures,
    TargetStatus,
)
from daemon.registers import bits

COLUMNS = ("table", "address", "count", "type", "unit", "name", "description")


def as_json() -> dict:
    """The whole map, machine-readable."""
    return {
        "product": rm.PRODUCT,
        "map_version": rm.MAP_VERSION,
        "addressing": "zero-based protocol addresses",
        "word_order": "32-bit values: ABCD (high word first) by default, CDAB configurable "
        "(modbus.word_order); see identity field word_order",
        "function_codes": sorted({*rm.SUPPORTED_FUNCTION_CODES, *bits.BIT_FUNCTION_CODES}),
        "max_read_count": rm.MAX_READ_COUNT,
        "mirror": {"from": "input", "to": "holding", "start": 0, "count": rm.READ_BLOCK_COUNT},
        "fields": [f.to_json() for f in rm.FIELDS],
    }


def _rows() -> list[tuple[str, ...]]:
    rows = []
    for f in rm.FIELDS:
        table = "input+holding" if f.mirrored else "holding (rw)"
        rows.append((table, str(f.address), str(f.count), str(f.type), f.unit, f.name,
                     f.description))
    return rows


def as_table() -> str:
    rows = [COLUMNS, *_rows()]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS) - 1)]
    lines = []
    for r in rows:
        cells = [r[i].ljust(widths[i]) for i in range(len(widths))]
        lines.append("  ".join([*cells, r[-1]]).rstrip())
    head = (f"sonotrack Modbus register map v{rm.MAP_VERSION}: zero-based addresses; input "
            f"registers 0..{rm.READ_BLOCK_COUNT - 1} are mirrored in holding registers; 32-bit "
            "values ABCD unless modbus.word_order = CDAB")
    return "\n".join([head, "", *lines])


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|").replace("*", "\\*")


def _md_table(fields: list[rm.Field]) -> list[str]:
    out = ["| address | count | type | unit | name | description |",
           "|--------:|------:|------|------|------|-------------|"]
    for f in fields:
        desc = f.description
        if f.writable:
            also = "".join(f" or {a}" for a in f.also)
            desc += (f" (range {_num(f.minimum)} .. {_num(f.maximum)}{also}, "
                     f"initial {_num(f.initial)})")
        out.append(f"| {f.address} | {f.count} | {f.type} | {f.unit} | `{f.name}` | "
                   f"{_md_escape(desc)} |")
    return out


def _num(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:g}" if isinstance(x, float) else str(x)


def _md_codes(title: str, codes: dict[int, str], key: str) -> list[str]:
    out = [f"**{title}**", "", f"| {key} | meaning |", "|---:|---|"]
    out += [f"| {k} | {_md_escape(v)} |" for k, v in sorted(codes.items())]
    return [*out, ""]


def _md_servo(by_group: dict[str, list[rm.Field]]) -> list[str]:
    return [
        "## Servo command (floats)",
        "",
        "The servo law's probe velocity (`daemon.servo`, docs/servo.md: frames, signs, limits), "
        "in the probe frame. It is 0 with VALID (bit 0 of `servo_flags`) clear unless the "
        "servo is enabled (`[servo] enabled`, `cmd_code` 9 / 10, coils 5 / 6, the page), the "
        "frame and the servoed targets are valid and an s* is set; the server zeroes it at the "
        "command's own expiry (its capture + `servo.timeout_s`, or the frame's expiry if "
        "sooner) on its own clock, like every value. The same command as scaled integers is "
        f"at {rm.INT_SERVO_BASE}.",
        "",
        *_md_table(by_group["servo"]),
        "",
        *_md_codes("`servo_flags` bits", rm.BY_NAME["servo_flags"].bits, "bit"),
    ]


def _md_integer_block(by_group: dict[str, list[rm.Field]]) -> list[str]:
    bf = rm.BY_NAME
    n_int = rm.INT_BLOCK_END - rm.INT_STATUS_BASE
    scales = ", ".join(f"{u or 'no unit'} as {sc.type} in {sc.unit}"
                       for u, sc in rm.INT_SCALES.items())
    t0 = by_group["integer target 0"]
    return [
        "## Integer block (controllers without floats)",
        "",
        "For controllers whose Modbus handles 16-bit integers only (a UR-class robot "
        "controller, a small PLC), the same values as scaled integers: "
        f"input registers {rm.INT_STATUS_BASE}..{rm.INT_BLOCK_END - 1} ({n_int} registers, "
        "one read), mirrored in holding registers like the rest. `value = register * scale`; "
        f"the scale follows the unit of the feature: {scales}. The times are uint16 in "
        f"{rm.INT_MS_SCALE:g} ms, saturating at 65535. Every value is rounded to the nearest "
        "count. int32 values (areas) take two registers in the word order.",
        "",
        "The block is written in the same step as the floats, from the same frame: VALID "
        "(bit 0 of `int_t<n>_flags`) is set exactly when the float block's is, and a target "
        "that is not valid, or expired, reads 0 with VALID clear. A value that does not fit "
        "its integer (e.g. more than 327.67 mm) sets OVERRANGE (bit 3) and clears this "
        "block's VALID for that target, its values 0 (fail safe: never a clipped number); the "
        "float block still carries it.",
        "",
        "### Integer status and the command handshake",
        "",
        *_md_table(by_group["integer status"] + by_group["command handshake"]),
        "",
        "### Integer servo command",
        "",
        *_md_table(by_group["integer servo"]),
        "",
        *_md_codes("`int_servo_flags` bits", bf["int_servo_flags"].bits, "bit"),
        *_md_codes("`cmd_state` values", bf["cmd_state"].values, "code"),
        *_md_codes("`cmd_reason` values", bf["cmd_reason"].values, "code"),
        f"### Integer targets (block n at {rm.INT_TARGET_BASE} + {rm.INT_TARGET_STRIDE} n, "
        f"n = 0..{rm.MAX_TARGETS - 1})",
        "",
        f"Target 0 is shown; target n's field is at the address plus {rm.INT_TARGET_STRIDE} n.",
        "",
        *_md_table(t0),
        "",
        *_md_codes("`t<n>_flags` and `int_t<n>_flags` bits", bf["int_t0_flags"].bits, "bit"),
        *_md_worked_example(),
    ]


def _example_context() -> rm.Context:
    """A frame for the worked example: target 0 tracked, s* set for cx_mm."""
    t = TargetFeatures(
        0, TargetStatus.TRACKING, True, area_px=4712.4, cx_px=312.25, cy_px=188.5,
        theta_deg=-12.5, semi_major_px=50.0, semi_minor_px=30.0, eccentricity=0.8,
        area_mm2=47.124, cx_mm=31.22, cy_mm=18.85, theta_mm_deg=-12.5, semi_major_mm=5.0,
        semi_minor_mm=3.0, iterations=12, quality=0.92)
    flags = (StatusFlags.RUNNING | StatusFlags.SOURCE_OK | StatusFlags.TARGET_ACQUIRED
             | StatusFlags.FEATURES_VALID | StatusFlags.CALIBRATION_LOADED)
    fv = FeatureVector(seq=70001, heartbeat=70001, t_capture_s=0.0, t_publish_s=0.0123,
                       wall_time_s=0.0, flags=flags, proc_ms=9.87, latency_ms=12.3,
                       profile="default", targets=(t,), desired={0: {"cx_mm": 32.47}})
    return rm.Context(fv, {"profile_ids": {"default": 0}}, "ABCD", handshake=(17, 1, 2, 0))


def _md_worked_example() -> list[str]:
    ctx = _example_context()
    regs = rm.encode_read_block(ctx)
    bf = rm.BY_NAME

    def row(name: str) -> str:
        f = bf[name]
        raw = regs[f.address:f.end]
        v = rm.decode_value(f, raw)
        shown = " ".join(str(r) for r in raw)
        if f.scale:
            meaning = f"{v * f.scale:.6g} {f.unit.split(' ')[-1]}"
        elif f.bits:
            meaning = ", ".join(d.split(":")[0] for b, d in f.bits.items() if v >> b & 1)
        elif f.values:
            meaning = f.values[v].split(":")[0]
        else:
            meaning = str(v)
        if f.type == rm.RegType.INT16 and raw[0] >= 0x8000:
            shown += f" (- 65536 = {v})"
        elif f.type == rm.RegType.INT32:
            shown += f" ({raw[0]} * 65536 + {raw[1]} = {v})"
        return f"| {f.address} | `{name}` | {shown} | {_md_escape(meaning)} |"

    names = ["int_status_flags", "int_heartbeat", "int_frame_seq", "cmd_echo_id", "cmd_state",
             "int_t0_frame_seq", "int_t0_flags", "int_t0_area_mm2", "int_t0_cx_mm",
             "int_t0_cy_mm", "int_t0_theta_mm_deg", "int_t0_e_cx_mm", "int_t0_frame_seq"]
    return [
        "### Worked example: a 16-bit-only controller",
        "",
        "A controller that reads each register as an unsigned 16-bit number (0..65535), as a "
        "UR-class robot's Modbus client does, polls registers "
        f"{rm.INT_STATUS_BASE}..{rm.INT_BLOCK_END - 1} (one FC03 or FC04 read of "
        f"{rm.INT_BLOCK_END - rm.INT_STATUS_BASE} registers where it can; else one signal "
        "per register). A frame with target 0 at (31.22, 18.85) mm, an area of 47.12 mm2, "
        "-12.5 deg, and s* = 32.47 mm set for cx_mm, after command 17 (ACQUIRE_SEED) is done, "
        "reads (ABCD):",
        "",
        "| address | name | registers read | meaning |",
        "|---:|---|---|---|",
        *[row(n) for n in names[:-1]],
        "",
        "The steps, with `s16(r) = r - 65536 if r >= 32768 else r`:",
        "",
        f"1. Read `int_t0_frame_seq` ({bf['int_t0_frame_seq'].address}), then the values, "
        "then `int_t0_frame_seq` again: the same number both times means every value read "
        "belongs to that one frame (a single read of the block always does). Watch "
        "`int_heartbeat` change (25 a second) to know the daemon is alive.",
        f"2. Use the values only when bit 0 (VALID) of `int_t0_flags` "
        f"({bf['int_t0_flags'].address}) is 1; skip the angle when bit 2 (ANGLE_UNDEFINED) "
        "is 1.",
        f"3. Positions and errors: `cx_mm = s16(r) * 0.01`, so `int_t0_e_cx_mm` "
        f"{regs[bf['int_t0_e_cx_mm'].address]} is s16 "
        f"{rm.decode_value(bf['int_t0_e_cx_mm'], regs[bf['int_t0_e_cx_mm'].address:])}, "
        "-1.25 mm (31.22 - 32.47).",
        "4. Areas are int32: `area = s32(hi * 65536 + lo) * 0.01` mm2 with the high word "
        "first (ABCD; with `modbus.word_order = \"CDAB\"` the low word comes first).",
        "5. A command: write its arguments, a new `cmd_id` (1013) and `cmd_code` (1000) "
        "(one FC16 1000..1013, or the arguments first and `cmd_code` last with FC06), then "
        "poll `cmd_echo_id` / `cmd_state` (210, 212) until the id is yours and the state is "
        "DONE (2) or FAILED (3, reason at 213).",
        "",
    ]


def _md_handshake(by_group: dict[str, list[rm.Field]]) -> list[str]:
    bf = rm.BY_NAME
    a = {n: bf[n].address for n in ("cmd_id", "cmd_code", "cmd_echo_id", "cmd_state",
                                   "cmd_reason")}
    return [
        "**Command handshake.** Write a new `cmd_id` (holding "
        f"{a['cmd_id']}) with the command (in the same FC16 as `cmd_code`, or before it). "
        f"As soon as the write is accepted, `cmd_echo_id` (input {a['cmd_echo_id']}) holds "
        f"that id and `cmd_state` (input {a['cmd_state']}) is EXECUTING (1), the previous "
        "command's state and reason cleared; when the daemon has carried it out, DONE (2), or "
        f"FAILED (3) with `cmd_reason` (input {a['cmd_reason']}) saying why. An acquisition "
        "is DONE when its target exists (state acquiring or tracking), FAILED (NOT_FOUND) when "
        "nothing was found there. NONE (0) is DONE at once. A refused write (an exception) "
        "changes none of them. The next command clears them. A PLC that does not change "
        "`cmd_id` between commands still sees each state in turn, but cannot tell two "
        "commands apart.",
        "",
    ]


def _md_profiles() -> list[str]:
    return [
        "**Profile numbers.** `cmd_profile` and `profile_index` use each calibration "
        "profile's `id` from the configuration (`[calibration.profiles.depth_75mm]` "
        "`id = 3`); ids are unique (a duplicate is refused when the configuration is "
        "loaded) and stay when profiles are added or removed. A profile without an `id` "
        "beside profiles with one has no number (65535 while it is active; Modbus cannot "
        "select it). Only a configuration in which no profile has an `id` numbers them by "
        "their sorted names (0, 1, ...), as map version 1 did: adding a profile then "
        "renumbers the others, so give every profile an `id`.",
        "",
    ]


def as_markdown() -> str:
    """The text of docs/registers.md (a test fails when the file differs)."""
    by_group: dict[str, list[rm.Field]] = {}
    for f in rm.FIELDS:
        by_group.setdefault(f.group, []).append(f)
    t0 = [f for f in rm.FIELDS if f.target == 0 and f.table == rm.Table.INPUT]
    d0 = by_group["desired 0"]
    bf = rm.BY_NAME
    L: list[str] = [
        "# Modbus register map",
        "",
        "<!-- generated by `python -m daemon.registermap --markdown > docs/registers.md`; "
        "do not edit (a test compares this file with the code) -->",
        "",
        f"Map version {rm.MAP_VERSION} (read it at input register "
        f"{bf['map_version'].address}). The same table is printed by `sonotrackd registers` "
        "(`--json` for a machine-readable copy).",
        "",
        "## Conventions",
        "",
        "- **Addresses are zero-based protocol addresses** (the number in the request). A PLC "
        "that counts from 1 (\"30001\", \"40001\") adds 1.",
        "- **Function codes**: 01 read coils, 02 read discrete inputs, 03 read holding "
        "registers, 04 read input registers, 05 write single coil, 06 write single register, "
        "15 write multiple coils, 16 write multiple registers. Every other function code is "
        "answered with exception 01.",
        f"- **Read-only data** lives in input registers 0..{rm.READ_BLOCK_COUNT - 1} (FC04) and "
        "is mirrored read-only at the same addresses in holding registers (FC03) for PLCs "
        "that only read holding registers.",
        "- **32-bit values** (uint32, int32, float32 IEEE 754) take two registers. Word order is "
        "configurable with `modbus.word_order`: `ABCD` (default, big-endian: high word at the "
        "lower address) or `CDAB` (word-swapped: low word first). Bytes inside a register are "
        "always big-endian. Check your setting by reading "
        f"`float_check` (input {bf['float_check'].address}..{bf['float_check'].end - 1}), "
        f"which is always {rm.FLOAT_CHECK_VALUE}: ABCD registers 0x449A 0x5000, CDAB 0x5000 "
        "0x449A. `word_order` (input "
        f"{bf['word_order'].address}) says which one is served.",
        "- **Strings** hold two ASCII characters per register, the first in the high byte, "
        "padded with NUL.",
        "- **Signed integers** (int16, int32) are two's complement: a register read as "
        "unsigned 0..65535 means `v - 65536` when it is 32768 or more.",
        f"- Registers inside 0..{rm.READ_BLOCK_COUNT - 1} that no field names are reserved "
        "and read 0.",
        f"- A read may span at most {rm.MAX_READ_COUNT} registers (exception 03 beyond).",
        "",
        "## Consistency and fail-safe",
        "",
        "- Each frame's block (identity, status and every target) is written in one step: a "
        "single read never returns half of one frame and half of the next. A read of input "
        f"registers {rm.STATUS_BASE}..{rm.TARGET_BASE + 2 * rm.TARGET_STRIDE - 1} "
        f"({rm.TARGET_BASE + 2 * rm.TARGET_STRIDE - rm.STATUS_BASE} registers) gets status "
        "and targets 0 and 1 of one frame; targets 2 and 3 "
        f"({rm.TARGET_BASE + 2 * rm.TARGET_STRIDE}..{rm.INT_STATUS_BASE - 1}) need a second "
        "read: every target block starts with its own copy of `frame_seq`, so compare it with "
        "the first read's to know whether both reads come from the same frame. The integer "
        f"block ({rm.INT_STATUS_BASE}..{rm.INT_BLOCK_END - 1}) is one read of its own, the "
        f"servo command ({rm.SERVO_BASE}..{rm.READ_BLOCK_COUNT - 1}) another.",
        "- **Valid bit**: `status_flags` bit 3 (FEATURES_VALID) and each target's "
        "`t<n>_flags` bit 0 (VALID). When the frame is not valid, or a target is not valid "
        "(not tracking, not converged, a value not finite), that target's VALID bit is clear "
        "and all its feature values, errors and iterations are 0 *in the same write*.",
        "- **Expiry**: every frame's values expire `loop.stale_periods` frame periods after "
        "their capture (default 3, 120 ms at 25 fps; `expiry_ms` says how long). The server "
        "enforces it on its own clock, in its own process, whatever the daemon's loop does "
        "(frozen, starved, busy): from the expiry on, until a fresh frame comes, every read "
        "gets FEATURES_VALID, SOURCE_OK and every target's VALID clear, DATA_STALE set and "
        "all values 0. No read ever returns VALID with values older than their expiry.",
        f"- **Age**: `data_age_ms` (input {bf['data_age_ms'].address}) is computed by the "
        "server at each read: the age of the values served at that moment, from their "
        f"capture, in ms, saturating at {rm.AGE_SATURATED_MS} (also before any data). A PLC "
        "can hold its own limit against it.",
        "- **Stale**: when the daemon publishes nothing for `modbus.stale_after_s` (default "
        "0.5 s), the block is rewritten with RUNNING cleared too (expired as above). A PLC "
        "should also watch `heartbeat`: it increments on every published loop tick (25 Hz) "
        "and wraps from 65535 to 0.",
        "- `frame_seq` (uint32) is the source's frame number and wraps at 2^32; gaps mean "
        "frames dropped by the source or the loop.",
        "- The **integer block** (below) is written in the same step as the floats, from the "
        "same values, with the same rules: not valid, or expired, is VALID clear and 0.",
        "- Targets are published in slot `target_id` (0.."
        f"{rm.MAX_TARGETS - 1}); targets with a higher id are not in the map.",
        "",
        "## Input registers (read-only; mirrored in holding registers)",
        "",
        "### Identity",
        "",
        *_md_table(by_group["identity"]),
        "",
        "### Status",
        "",
        *_md_table(by_group["status"]),
        "",
        *_md_codes("`status_flags` bits", bf["status_flags"].bits, "bit"),
        *_md_codes("`error_code` values", bf["error_code"].values, "code"),
        f"### Targets (block n at {rm.TARGET_BASE} + {rm.TARGET_STRIDE} n, n = 0.."
        f"{rm.MAX_TARGETS - 1})",
        "",
        "Target 0 is shown; target n's field `t<n>_...` is at the address shown plus "
        f"{rm.TARGET_STRIDE} n. Errors `e = s - s*` use the desired values written below "
        "(orientation errors wrap to [-90, 90)); they are 0 where no `s*` is set.",
        "",
        *_md_table(t0),
        "",
        *_md_codes("`t<n>_flags` bits", bf["t0_flags"].bits, "bit"),
        *_md_codes("`t<n>_state` values", bf["t0_state"].values, "code"),
        *_md_integer_block(by_group),
        *_md_servo(by_group),
        "## Holding registers (read-write)",
        "",
        f"Writes anywhere else (the mirror 0..{rm.READ_BLOCK_COUNT - 1}, unmapped addresses) "
        "are refused with exception 02. With `modbus.read_only = true` every write is refused "
        "with exception 02.",
        "",
        "### Command",
        "",
        *_md_table(by_group["command"]),
        "",
        *_md_codes("`cmd_code` values", bf["cmd_code"].values, "code"),
        "A command executes when `cmd_code` is written, alone (FC06) or together with its "
        "arguments in one FC16 write; arguments written earlier stay in place, so a PLC may "
        "write them first and `cmd_code` last. Writing the same code again executes it again. "
        "Every write is checked first: a value outside its range, a NaN, an unknown command "
        "or a profile number with no profile is refused with **exception 03** and changes "
        "nothing; when the daemon's command queue is full the write is refused with "
        "**exception 06** (busy) and changes nothing. Each accepted command increments "
        f"`commands_accepted` (input {bf['commands_accepted'].address}) and sets "
        f"`last_command` (input {bf['last_command'].address}) at once; the tracker carries "
        "it out between two frames.",
        "",
        *_md_handshake(by_group),
        *_md_profiles(),
        f"### Desired features `s*` (block n at {rm.DESIRED_BASE} + {rm.DESIRED_STRIDE} n)",
        "",
        f"Target 0 is shown; target n's block is at the address plus {rm.DESIRED_STRIDE} n. "
        "`t<n>_desired_mask` bit i enables `s*` of " + ", ".join(
            f"bit {i} `{s}`" for i, s in enumerate(SERVO_FIELDS)) + ". Every accepted write "
        "into a block sends that target's enabled `s*` to the tracker (a mask of 0 clears "
        "them); the target's DESIRED_SET bit shows when the tracker uses them.",
        "",
        *_md_table(d0),
        "",
        *bits.markdown().splitlines(),
        "",
        "## Exceptions",
        "",
        "| code | when |",
        "|---:|---|",
        "| 01 | function code other than 01, 02, 03, 04, 05, 06, 15, 16 |",
        "| 02 | read or write of an unmapped address (registers, bits, coils); write into the "
        "read-only mirror; any write in read-only mode |",
        "| 03 | written value out of range or NaN, unknown command, no such profile; read of 0 "
        f"or more than {rm.MAX_READ_COUNT} registers or 2000 bits; two coils ON in one write; "
        "a coil value other than 0xFF00 / 0x0000; a request body that does not fit its "
        "function code |",
        "| 06 | command queue full (retry) |",
        "| 0B | TCP request for another unit id |",
        "",
        "Over RTU, requests for other unit ids are ignored (another device on the line). "
        "Unit id 0 in `modbus.unit_id` answers every id.",
        "",
    ]
    return "\n".join(L)


def configure(parser: argparse.ArgumentParser) -> None:
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--json", action="store_true", help="print the map as JSON")
    g.add_argument("--markdown", action="store_true",
                   help="print docs/registers.md (regenerate the document)")


def run(args: argparse.Namespace) -> int:
    if args.json:
        text = json.dumps(as_json(), indent=2)
    elif args.markdown:
        text = as_markdown()
    else:
        text = as_table()
    sys.stdout.write(text if text.endswith("\n") else text + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m daemon.registermap",
                                     description=__doc__.splitlines()[0])
    configure(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
