"""Control tables of the DYNAMIXEL models we drive (Protocol 2.0 firmware).

MX-28(2.0), MX-64(2.0), XM430-W350 and XM430-W210 share the same addresses (ROBOTIS
e-manual control tables); they differ in model number, defaults and a few ranges (current
limit, velocity limit, which operating modes exist; MX-28 has "Present Load" where the others
have "Present Current" and no current control).

Each :class:`Field` states address, size (bytes), access ("R" or "RW"), area (EEPROM fields
can only be written while torque is off), factory default, and the value range. Ranges that
depend on another field (goal position within the position limits, goal velocity within the
velocity limit, ...) name that field in ``limit_low`` / ``limit_high``; the servo answers a
write outside them with a data limit error, and a write outside ``lo..hi`` with a data range
error.

Defaults follow the e-manual control tables (ROBOTIS-GIT/emanual docs/en/dxl/mx/mx-64-2.md,
mx-28-2.md, x/xm430-w350.md, x/xm430-w210.md); the firmware versions are typical values.

Units (e-manual): position 1 tick = 360/4096 deg; velocity 1 unit = 0.229 rev/min;
profile acceleration 1 unit = 214.577 rev/min^2; current 1 unit = 3.36 mA (MX-64),
2.69 mA (XM430); return delay 1 unit = 2 us; voltage 0.1 V; temperature 1 degC.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

# Shared addresses (used by the driver; same on all four models)
ADDR_MODEL_NUMBER = 0
ADDR_FIRMWARE_VERSION = 6
ADDR_ID = 7
ADDR_BAUD_RATE = 8
ADDR_RETURN_DELAY_TIME = 9
ADDR_DRIVE_MODE = 10
ADDR_OPERATING_MODE = 11
ADDR_HOMING_OFFSET = 20
ADDR_CURRENT_LIMIT = 38
ADDR_ACCELERATION_LIMIT = 40
ADDR_VELOCITY_LIMIT = 44
ADDR_MAX_POSITION_LIMIT = 48
ADDR_MIN_POSITION_LIMIT = 52
ADDR_SHUTDOWN = 63
ADDR_TORQUE_ENABLE = 64
ADDR_LED = 65
ADDR_STATUS_RETURN_LEVEL = 68
ADDR_REGISTERED_INSTRUCTION = 69
ADDR_HARDWARE_ERROR_STATUS = 70
ADDR_POSITION_D_GAIN = 80
ADDR_POSITION_I_GAIN = 82
ADDR_POSITION_P_GAIN = 84
ADDR_GOAL_CURRENT = 102
ADDR_GOAL_VELOCITY = 104
ADDR_PROFILE_ACCELERATION = 108
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_MOVING = 122
ADDR_MOVING_STATUS = 123
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
ADDR_PRESENT_INPUT_VOLTAGE = 144
ADDR_PRESENT_TEMPERATURE = 146

# One contiguous block read every control cycle: current (2) + velocity (4) + position (4)
ADDR_STATE_BLOCK = ADDR_PRESENT_CURRENT
LEN_STATE_BLOCK = 10

OP_MODE_CURRENT = 0
OP_MODE_VELOCITY = 1
OP_MODE_POSITION = 3
OP_MODE_EXTENDED_POSITION = 4
OP_MODE_CURRENT_BASED_POSITION = 5
OP_MODE_PWM = 16

EXTENDED_POSITION_RANGE = 1_048_575  # goal position in mode 4: -1,048,575 .. 1,048,575 ticks
TICKS_PER_REV = 4096
RPM_PER_VELOCITY_UNIT = 0.229
RPM2_PER_ACCEL_UNIT = 214.577

# Hardware Error Status (address 70) bits
HW_ERROR_BITS = {
    0x01: "input voltage error",
    0x04: "overheating error",
    0x08: "motor encoder error",
    0x10: "electrical shock error",
    0x20: "overload error",
}
HW_ERR_INPUT_VOLTAGE = 0x01
HW_ERR_OVERHEATING = 0x04
HW_ERR_MOTOR_ENCODER = 0x08
HW_ERR_ELECTRICAL_SHOCK = 0x10
HW_ERR_OVERLOAD = 0x20


def decode_hardware_error(status: int) -> list[str]:
    """Names of the bits set in a Hardware Error Status byte (unknown bits as ``bit N``)."""
    names = [name for bit, name in HW_ERROR_BITS.items() if status & bit]
    for n in range(8):
        if status & (1 << n) and (1 << n) not in HW_ERROR_BITS:
            names.append(f"bit {n}")
    return names


@dataclass(frozen=True)
class Field:
    """One control-table item."""

    name: str
    address: int
    size: int  # bytes: 1, 2 or 4
    access: str  # "R" or "RW"
    eeprom: bool  # EEPROM area: writable only while torque is off
    default: int = 0
    lo: int = 0
    hi: int = 0
    signed: bool = False
    limit_low: str | None = None  # field whose value bounds writes from below ("-name" = negated)
    limit_high: str | None = None

    @property
    def writable(self) -> bool:
        return self.access == "RW"


def _f(name, address, size, access, eeprom, default=0, lo=0, hi=None, signed=False,
       limit_low=None, limit_high=None) -> Field:
    if hi is None:
        hi = (1 << (8 * size)) - 1 if not signed else (1 << (8 * size - 1)) - 1
    return Field(name, address, size, access, eeprom, default, lo, hi, signed, limit_low, limit_high)


def _base_fields() -> list[Field]:
    """The XM430 / MX(2.0) table; per-model differences are patched below."""
    E, R = True, False
    return [
        # ---- EEPROM ----
        _f("Model Number", 0, 2, "R", E),
        _f("Model Information", 2, 4, "R", E),
        _f("Firmware Version", 6, 1, "R", E),
        _f("ID", 7, 1, "RW", E, 1, 0, 252),
        _f("Baud Rate", 8, 1, "RW", E, 1, 0, 7),
        _f("Return Delay Time", 9, 1, "RW", E, 250, 0, 254),
        _f("Drive Mode", 10, 1, "RW", E, 0, 0, 13),
        _f("Operating Mode", 11, 1, "RW", E, 3, 0, 16),
        _f("Secondary(Shadow) ID", 12, 1, "RW", E, 255, 0, 255),
        _f("Protocol Type", 13, 1, "RW", E, 2, 1, 2),
        _f("Homing Offset", 20, 4, "RW", E, 0, -1_044_479, 1_044_479, signed=True),
        _f("Moving Threshold", 24, 4, "RW", E, 10, 0, 1023),
        _f("Temperature Limit", 31, 1, "RW", E, 80, 0, 100),
        _f("Max Voltage Limit", 32, 2, "RW", E, 160, 95, 160),
        _f("Min Voltage Limit", 34, 2, "RW", E, 95, 95, 160),
        _f("PWM Limit", 36, 2, "RW", E, 885, 0, 885),
        _f("Current Limit", 38, 2, "RW", E, 1193, 0, 1193),
        _f("Acceleration Limit", 40, 4, "RW", E, 32767, 0, 32767),
        _f("Velocity Limit", 44, 4, "RW", E, 200, 0, 1023),
        _f("Max Position Limit", 48, 4, "RW", E, 4095, 0, 4095),
        _f("Min Position Limit", 52, 4, "RW", E, 0, 0, 4095),
        _f("Shutdown", 63, 1, "RW", E, 52, 0, 255),
        # ---- RAM ----
        _f("Torque Enable", 64, 1, "RW", R, 0, 0, 1),
        _f("LED", 65, 1, "RW", R, 0, 0, 1),
        _f("Status Return Level", 68, 1, "RW", R, 2, 0, 2),
        _f("Registered Instruction", 69, 1, "R", R, 0, 0, 1),
        _f("Hardware Error Status", 70, 1, "R", R, 0),
        _f("Velocity I Gain", 76, 2, "RW", R, 1920, 0, 16383),
        _f("Velocity P Gain", 78, 2, "RW", R, 100, 0, 16383),
        _f("Position D Gain", 80, 2, "RW", R, 0, 0, 16383),
        _f("Position I Gain", 82, 2, "RW", R, 0, 0, 16383),
        _f("Position P Gain", 84, 2, "RW", R, 800, 0, 16383),
        _f("Feedforward 2nd Gain", 88, 2, "RW", R, 0, 0, 16383),
        _f("Feedforward 1st Gain", 90, 2, "RW", R, 0, 0, 16383),
        _f("Bus Watchdog", 98, 1, "RW", R, 0, 0, 127),
        _f("Goal PWM", 100, 2, "RW", R, 0, -885, 885, signed=True,
           limit_low="-PWM Limit", limit_high="PWM Limit"),
        _f("Goal Current", 102, 2, "RW", R, 0, -1193, 1193, signed=True,
           limit_low="-Current Limit", limit_high="Current Limit"),
        _f("Goal Velocity", 104, 4, "RW", R, 0, -1023, 1023, signed=True,
           limit_low="-Velocity Limit", limit_high="Velocity Limit"),
        _f("Profile Acceleration", 108, 4, "RW", R, 0, 0, 32767, limit_high="Acceleration Limit"),
        _f("Profile Velocity", 112, 4, "RW", R, 0, 0, 32767),
        # Goal Position: lo/hi are the extended-mode range; in position mode the position
        # limits apply (handled by the servo model, which knows the operating mode)
        _f("Goal Position", 116, 4, "RW", R, 0, -EXTENDED_POSITION_RANGE, EXTENDED_POSITION_RANGE,
           signed=True, limit_low="Min Position Limit", limit_high="Max Position Limit"),
        _f("Realtime Tick", 120, 2, "R", R, 0, 0, 32767),
        _f("Moving", 122, 1, "R", R, 0, 0, 1),
        _f("Moving Status", 123, 1, "R", R, 0),
        _f("Present PWM", 124, 2, "R", R, 0, signed=True),
        _f("Present Current", 126, 2, "R", R, 0, signed=True),
        _f("Present Velocity", 128, 4, "R", R, 0, signed=True),
        _f("Present Position", 132, 4, "R", R, 0, signed=True),
        _f("Velocity Trajectory", 136, 4, "R", R, 0, signed=True),
        _f("Position Trajectory", 140, 4, "R", R, 0, signed=True),
        _f("Present Input Voltage", 144, 2, "R", R, 120),
        _f("Present Temperature", 146, 1, "R", R, 30),
    ]


@dataclass(frozen=True)
class ModelSpec:
    """One DYNAMIXEL model: identity, table, and the physical numbers the simulator uses."""

    name: str  # e.g. "MX-64(2.0)"
    key: str  # short lower-case name used on the command line, e.g. "mx-64"
    model_number: int
    firmware_version: int
    fields: tuple[Field, ...]
    operating_modes: tuple[int, ...]
    current_unit_mA: float  # Present Current unit (MX-28: Present Load, 0.1 %)
    stall_current_units: int  # |Present Current| at stall, for the load model
    no_load_rpm: float = 60.0  # speed at 12 V without load: the motor cannot go faster
    table_size: int = 147  # bytes up to and including Present Temperature

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(f"{self.name} has no control-table item {name!r}")

    def field_at(self, address: int) -> Field | None:
        for f in self.fields:
            if f.address == address:
                return f
        return None

    def fields_overlapping(self, address: int, length: int) -> list[Field]:
        end = address + length
        return [f for f in self.fields if f.address < end and address < f.address + f.size]


def _patched(fields: list[Field], **changes: dict) -> tuple[Field, ...]:
    out = []
    for f in fields:
        if f.name in changes:
            f = replace(f, **changes[f.name])
        out.append(f)
    return tuple(out)


def _without(fields: list[Field], *names: str) -> list[Field]:
    return [f for f in fields if f.name not in names]


def _mx28() -> ModelSpec:
    base = _without(_base_fields(), "Current Limit", "Goal Current")
    fields = _patched(
        base,
        **{
            "Velocity Limit": {"default": 380},
            "Position P Gain": {"default": 850},
            # MX-28 reports Present Load (0.1 % of max torque) at the Present Current address
            "Present Current": {"name": "Present Load"},
            "Model Number": {"default": 30},
            "Firmware Version": {"default": 46},
            "Drive Mode": {"hi": 5},
        },
    )
    return ModelSpec("MX-28(2.0)", "mx-28", 30, 46, fields, (1, 3, 4, 16), 0.1, 1000, 55.0)


def _mx64() -> ModelSpec:
    fields = _patched(
        _base_fields(),
        **{
            "Current Limit": {"default": 1941, "hi": 1941},
            "Goal Current": {"lo": -1941, "hi": 1941},
            "Velocity Limit": {"default": 435},
            "Position P Gain": {"default": 850},
            "Model Number": {"default": 311},
            "Firmware Version": {"default": 46},
            "Drive Mode": {"hi": 5},
        },
    )
    return ModelSpec("MX-64(2.0)", "mx-64", 311, 46, fields, (0, 1, 3, 4, 5, 16), 3.36, 1941, 63.0)


def _xm430(variant: str) -> ModelSpec:
    number = {"W350": 1020, "W210": 1030}[variant]
    vlim = {"W350": 350, "W210": 330}[variant]
    rpm = {"W350": 46.0, "W210": 77.0}[variant]
    fields = _patched(
        _base_fields(),
        **{
            "Velocity Limit": {"default": vlim},
            "Model Number": {"default": number},
            "Firmware Version": {"default": 38},
        },
    )
    return ModelSpec(f"XM430-{variant}", f"xm430-{variant.lower()}", number, 38, fields,
                     (0, 1, 3, 4, 5, 16), 2.69, 1193, rpm)


MODELS: dict[str, ModelSpec] = {
    m.key: m for m in (_mx28(), _mx64(), _xm430("W350"), _xm430("W210"))
}
MODELS_BY_NUMBER: dict[int, ModelSpec] = {m.model_number: m for m in MODELS.values()}


def model_spec(name_or_number: str | int) -> ModelSpec:
    """Look a model up by short name ("mx-64", "MX-64(2.0)", "xm430-w350") or model number."""
    if isinstance(name_or_number, int):
        try:
            return MODELS_BY_NUMBER[name_or_number]
        except KeyError:
            raise KeyError(
                f"unknown DYNAMIXEL model number {name_or_number}; known: "
                + ", ".join(f"{m.model_number} ({m.name})" for m in MODELS.values())
            ) from None
    key = name_or_number.strip().lower().replace("(2.0)", "").replace("_", "-")
    if key in MODELS:
        return MODELS[key]
    raise KeyError(f"unknown DYNAMIXEL model {name_or_number!r}; known: {', '.join(MODELS)}")


def model_name(model_number: int) -> str:
    """Readable name for a model number (``"unknown model N"`` if not in our tables)."""
    spec = MODELS_BY_NUMBER.get(model_number)
    return spec.name if spec else f"unknown model {model_number}"
