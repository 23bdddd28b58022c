"""The Modbus register map and what its registers mean, apart from any protocol stack.

As pymodbus keeps its data store apart from the server, the map is data and semantics here and
the server lives in ``daemon.drivers.modbus``:

- ``table``: the fields (addresses, types, units, ranges, value getters) and the identity;
- ``codec``: registers <-> values, the whole read block of one frame in one go;
- ``writes``: the count limit of reads, the validation of writes and the command they carry;
- ``handshake``: the command handshake (``cmd_echo_id`` .. ``cmd_reason``) as pure functions.

Every public name of the four is importable from ``daemon.registers`` (``rm.FIELDS``,
``rm.encode_read_block``, ``rm.decide_write``, ...).
"""

from daemon.features import target_publishable
from daemon.registers.codec import (
    decode_block,
    decode_field,
    decode_scaled,
    decode_value,
    encode_read_block,
    encode_value,
)
from daemon.registers.handshake import CommandStatus, Handshake, finished, started
from daemon.registers.table import (
    AGE_SATURATED_MS,
    ANY_TARGET,
    BY_NAME,
    COMMAND_BASE,
    COMMAND_HELP,
    DESIRED_BASE,
    DESIRED_RANGES,
    DESIRED_STRIDE,
    FIELDS,
    FLOAT_CHECK_VALUE,
    HANDSHAKE_BASE,
    IDENTITY_BASE,
    INT_BLOCK_END,
    INT_MS_SCALE,
    INT_RANGES,
    INT_SCALES,
    INT_SERVO_BASE,
    INT_STATUS_BASE,
    INT_TARGET_BASE,
    INT_TARGET_SCALES,
    INT_TARGET_STRIDE,
    MAP_VERSION,
    MAX_IMAGE_PX,
    MAX_READ_COUNT,
    MAX_TARGETS,
    NO_PROFILE,
    PRODUCT,
    READ_BLOCK_COUNT,
    READ_FIELDS,
    SERVO_AXES,
    SERVO_BASE,
    SERVO_COUNT,
    SERVO_FLAG_ACTIVE,
    SERVO_FLAG_LIMITED,
    SERVO_FLAG_OVERRANGE,
    SERVO_FLAG_VALID,
    STATUS_BASE,
    SUPPORTED_FUNCTION_CODES,
    TARGET_BASE,
    TARGET_FLAG_ANGLE_UNDEFINED,
    TARGET_FLAG_DESIRED_SET,
    TARGET_FLAG_OVERRANGE,
    TARGET_FLAG_VALID,
    TARGET_STATE_CODES,
    TARGET_STRIDE,
    WRITE_FIELDS,
    Command,
    CommandState,
    Context,
    Field,
    Getter,
    IntScale,
    RegType,
    Table,
    data_age_ms,
    fields_overlapping,
    holding_ranges,
    identity_from_settings,
    profile_numbers,
    profile_table,
    scale_to_int,
    servo_values,
)
from daemon.registers.writes import (
    WRITE_FUNCTION_CODES,
    Refusal,
    WriteDecision,
    check_read,
    decide_write,
    decode_command,
    value_in_range,
)

__all__ = [
    "INT_BLOCK_END", "INT_SERVO_BASE", "SERVO_AXES", "SERVO_BASE", "SERVO_COUNT",
    "SERVO_FLAG_ACTIVE", "SERVO_FLAG_LIMITED", "SERVO_FLAG_OVERRANGE", "SERVO_FLAG_VALID",
    "servo_values",
    "HANDSHAKE_BASE", "INT_MS_SCALE", "INT_RANGES", "INT_SCALES", "INT_STATUS_BASE",
    "INT_TARGET_BASE", "INT_TARGET_SCALES", "INT_TARGET_STRIDE", "TARGET_FLAG_ANGLE_UNDEFINED",
    "TARGET_FLAG_OVERRANGE", "CommandState", "CommandStatus", "Handshake", "IntScale",
    "decode_scaled",
    "finished", "profile_numbers", "profile_table", "scale_to_int", "started",
    "AGE_SATURATED_MS", "ANY_TARGET", "BY_NAME", "COMMAND_BASE", "COMMAND_HELP", "DESIRED_BASE",
    "DESIRED_RANGES",
    "DESIRED_STRIDE", "FIELDS", "FLOAT_CHECK_VALUE", "IDENTITY_BASE", "MAP_VERSION",
    "MAX_IMAGE_PX", "MAX_READ_COUNT", "MAX_TARGETS", "NO_PROFILE", "PRODUCT", "READ_BLOCK_COUNT",
    "READ_FIELDS", "STATUS_BASE", "SUPPORTED_FUNCTION_CODES", "TARGET_BASE",
    "TARGET_FLAG_DESIRED_SET", "TARGET_FLAG_VALID", "TARGET_STATE_CODES", "TARGET_STRIDE",
    "WRITE_FIELDS", "WRITE_FUNCTION_CODES", "Command", "Context", "Field", "Getter", "RegType",
    "Refusal", "Table", "WriteDecision", "check_read", "data_age_ms", "decide_write",
    "decode_block",
    "decode_command", "decode_field", "decode_value", "encode_read_block", "encode_value",
    "fields_overlapping", "holding_ranges", "identity_from_settings", "target_publishable",
    "value_in_range",
]
