"""The Dynamixel XM430-W350-R control table (Protocol 2.0) as data, and its units in SI.

Source of every address, size, access, range and default below: the ROBOTIS e-manual page of the
XM430-W350-R (datasheet), unless a field's comment says ``assumption``. The SI scales of
position, velocity and current come from :class:`urdf.spec.ServoSpec` (one place for the servo's
numbers); the torque constant is ServoSpec's stall-point ratio (4.1 N m / 2.3 A at 12 V,
datasheet), which is an assumption away from the stall point: at low current the gearbox friction
dominates and the real torque is lower than ``Kt * I``.

Units after :meth:`Field.to_si`: rad (position), rad/s (velocity), rad/s^2 (profile
acceleration), A (current), V (voltage), s (return delay, realtime tick), fraction of full duty
(PWM, 1.0 = 100 %), degC (temperature: the one non-SI unit, said by the name ``temperature_c``).
Fields without a physical unit (IDs, modes, flags, gains, bit fields) have ``unit == ""`` and
``scale == 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from urdf.spec import ServoSpec

#: The servo's documented numbers (model number, unit scales, torque constant). datasheet.
SPEC = ServoSpec()

#: Model Number register value of the XM430-W350-R (datasheet, via urdf.spec.ServoSpec).
MODEL_NUMBER = SPEC.model_number

#: Profile Acceleration unit, rad/s^2 (datasheet: 214.577 rev/min^2 per unit).
ACCELERATION_UNIT_RAD_S2 = 214.577 * 2.0 * math.pi / 3600.0
#: PWM unit as a fraction of full duty (datasheet: 0.113 % per unit, 885 = 100 %).
PWM_UNIT = 1.0 / 885.0
#: Input voltage unit, V (datasheet: 0.1 V per unit).
VOLTAGE_UNIT_V = 0.1
#: Return Delay Time unit, s (datasheet: 2 us per unit).
RETURN_DELAY_UNIT_S = 2e-6
#: Realtime Tick unit, s (datasheet: 1 ms per unit, wraps at 32767).
TICK_UNIT_S = 1e-3

Access = Literal["R", "RW"]
Area = Literal["EEPROM", "RAM"]

#: Operating Mode values (datasheet, address 11).
OPERATING_MODES: dict[int, str] = {
    0: "current",
    1: "velocity",
    3: "position",
    4: "extended position",
    5: "current-based position",
    16: "PWM",
}
CURRENT_MODE = 0
VELOCITY_MODE = 1
POSITION_MODE = 3
EXTENDED_POSITION_MODE = 4
CURRENT_BASED_POSITION_MODE = 5
PWM_MODE = 16

#: Hardware Error Status (address 70) bit -> name (datasheet).
HARDWARE_ERROR_BITS: dict[int, str] = {
    0: "input voltage",
    2: "overheating",
    3: "motor encoder",
    4: "electrical shock",
    5: "overload",
}

#: Baud Rate index (address 8) -> bit/s (datasheet).
BAUD_RATES: dict[int, int] = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000,
                              5: 3_000_000, 6: 4_000_000, 7: 4_500_000}

#: Goal/Present Position range in the extended and current-based position modes, units
#: (datasheet: -1,048,575 .. 1,048,575, i.e. +-256 rev).
EXTENDED_POSITION_RANGE = (-1_048_575, 1_048_575)


@dataclass(frozen=True)
class Field:
    """One control-table item.

    ``low``/``high``: the documented range of the raw value (a write outside it is a Data Range
    error); ``choices``: the only allowed values, when the item is an enumeration. ``limit``: the
    name of the EEPROM item that bounds a goal (a write beyond it is a Data Limit error; see
    :func:`limit_range`). ``scale``: SI units per raw unit.
    """

    name: str
    address: int
    size: int
    access: Access
    area: Area
    signed: bool = False
    unit: str = ""
    scale: float = 1.0
    default: int = 0
    low: int | None = None
    high: int | None = None
    choices: tuple[int, ...] | None = None
    limit: str | None = None

    @property
    def end(self) -> int:
        """One past the last address of the item."""
        return self.address + self.size

    @property
    def writable(self) -> bool:
        return self.access == "RW"

    @property
    def raw_range(self) -> tuple[int, int]:
        """Smallest and largest raw value the item can hold (its range, else its bytes)."""
        bits = 8 * self.size
        lo_b, hi_b = ((-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if self.signed
                      else (0, (1 << bits) - 1))
        return (lo_b if self.low is None else self.low, hi_b if self.high is None else self.high)

    def in_range(self, raw: int) -> bool:
        """Whether ``raw`` is an allowed value (choices and documented range)."""
        if self.choices is not None:
            return raw in self.choices
        lo, hi = self.raw_range
        return lo <= raw <= hi

    def encode(self, raw: int) -> bytes:
        """Little-endian bytes of ``raw`` (two's complement when signed)."""
        raw = int(raw)
        bits = 8 * self.size
        lo, hi = ((-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if self.signed
                  else (0, (1 << bits) - 1))
        if not lo <= raw <= hi:
            raise ValueError(f"{self.name}: {raw} does not fit {self.size} "
                             f"{'signed' if self.signed else 'unsigned'} byte(s)")
        return (raw & ((1 << bits) - 1)).to_bytes(self.size, "little")

    def decode(self, data: bytes | bytearray | list[int]) -> int:
        """The raw value of ``data`` (exactly ``size`` little-endian bytes)."""
        if len(data) != self.size:
            raise ValueError(f"{self.name}: needs {self.size} byte(s), got {len(data)}")
        return int.from_bytes(bytes(data), "little", signed=self.signed)

    def to_si(self, raw: int) -> float:
        """Raw register value -> SI (see the module docstring for the units)."""
        return float(raw) * self.scale

    def from_si(self, value: float) -> int:
        """SI value -> the nearest raw value; ``ValueError`` outside the item's range."""
        if not math.isfinite(value):
            raise ValueError(f"{self.name}: {value!r} is not a finite number")
        raw = round(value / self.scale)
        if not self.in_range(raw):
            lo, hi = self.raw_range
            raise ValueError(f"{self.name}: {value:g} {self.unit} is raw {raw}, outside "
                             f"{lo}..{hi} (address {self.address})")
        return raw


def _f(name: str, address: int, size: int, access: Access, **kw) -> Field:
    area: Area = "EEPROM" if address < 64 else "RAM"
    return Field(name, address, size, access, area, **kw)


_POS = SPEC.position_unit_rad
_VEL = SPEC.velocity_unit_rad_s
_CUR = SPEC.current_unit_a

#: The XM430-W350-R items (datasheet) in address order. Defaults are the factory values; the
#: firmware version (48, i.e. v4.8) and the "present" values of a servo at rest are assumptions.
FIELDS: tuple[Field, ...] = (
    # EEPROM: writable only with Torque Enable = 0 (else Access error).
    _f("model_number", 0, 2, "R", default=MODEL_NUMBER),
    _f("model_information", 2, 4, "R"),
    _f("firmware_version", 6, 1, "R", default=48),
    _f("id", 7, 1, "RW", default=1, low=0, high=252),
    _f("baud_rate", 8, 1, "RW", default=1, low=0, high=7),
    _f("return_delay_time", 9, 1, "RW", unit="s", scale=RETURN_DELAY_UNIT_S, default=250,
       low=0, high=254),
    _f("drive_mode", 10, 1, "RW", default=0, low=0, high=13),
    _f("operating_mode", 11, 1, "RW", default=POSITION_MODE, choices=tuple(OPERATING_MODES)),
    _f("secondary_id", 12, 1, "RW", default=255, low=0, high=255),
    _f("protocol_type", 13, 1, "RW", default=2, choices=(1, 2)),
    _f("homing_offset", 20, 4, "RW", signed=True, unit="rad", scale=_POS, low=-1_044_479,
       high=1_044_479),
    _f("moving_threshold", 24, 4, "RW", unit="rad/s", scale=_VEL, default=10, low=0, high=1023),
    _f("temperature_limit", 31, 1, "RW", unit="degC", default=80, low=0, high=100),
    _f("max_voltage_limit", 32, 2, "RW", unit="V", scale=VOLTAGE_UNIT_V, default=160, low=95,
       high=160),
    _f("min_voltage_limit", 34, 2, "RW", unit="V", scale=VOLTAGE_UNIT_V, default=95, low=95,
       high=160),
    _f("pwm_limit", 36, 2, "RW", unit="1", scale=PWM_UNIT, default=885, low=0, high=885),
    _f("current_limit", 38, 2, "RW", unit="A", scale=_CUR, default=SPEC.current_limit_units,
       low=0, high=SPEC.current_limit_units),
    _f("velocity_limit", 44, 4, "RW", unit="rad/s", scale=_VEL, default=200, low=0, high=1023),
    _f("max_position_limit", 48, 4, "RW", unit="rad", scale=_POS, default=4095, low=0,
       high=4095),
    _f("min_position_limit", 52, 4, "RW", unit="rad", scale=_POS, default=0, low=0, high=4095),
    _f("shutdown", 63, 1, "RW", default=0b110100, low=0, high=255),
    # RAM
    _f("torque_enable", 64, 1, "RW", default=0, low=0, high=1),
    _f("led", 65, 1, "RW", default=0, low=0, high=1),
    _f("status_return_level", 68, 1, "RW", default=2, low=0, high=2),
    _f("registered_instruction", 69, 1, "R"),
    _f("hardware_error_status", 70, 1, "R"),
    _f("velocity_i_gain", 76, 2, "RW", default=1920, low=0, high=16383),
    _f("velocity_p_gain", 78, 2, "RW", default=100, low=0, high=16383),
    _f("position_d_gain", 80, 2, "RW", default=0, low=0, high=16383),
    _f("position_i_gain", 82, 2, "RW", default=0, low=0, high=16383),
    _f("position_p_gain", 84, 2, "RW", default=800, low=0, high=16383),
    _f("feedforward_2nd_gain", 88, 2, "RW", default=0, low=0, high=16383),
    _f("feedforward_1st_gain", 90, 2, "RW", default=0, low=0, high=16383),
    _f("bus_watchdog", 98, 1, "RW", default=0, low=0, high=127),
    _f("goal_pwm", 100, 2, "RW", signed=True, unit="1", scale=PWM_UNIT, default=885,
       low=-885, high=885, limit="pwm_limit"),
    _f("goal_current", 102, 2, "RW", signed=True, unit="A", scale=_CUR,
       default=SPEC.current_limit_units, low=-SPEC.current_limit_units,
       high=SPEC.current_limit_units, limit="current_limit"),
    _f("goal_velocity", 104, 4, "RW", signed=True, unit="rad/s", scale=_VEL, low=-1023,
       high=1023, limit="velocity_limit"),
    _f("profile_acceleration", 108, 4, "RW", unit="rad/s^2", scale=ACCELERATION_UNIT_RAD_S2,
       low=0, high=32767),
    _f("profile_velocity", 112, 4, "RW", unit="rad/s", scale=_VEL, low=0, high=32767),
    _f("goal_position", 116, 4, "RW", signed=True, unit="rad", scale=_POS,
       low=EXTENDED_POSITION_RANGE[0], high=EXTENDED_POSITION_RANGE[1],
       limit="position_limits"),
    _f("realtime_tick", 120, 2, "R", unit="s", scale=TICK_UNIT_S),
    _f("moving", 122, 1, "R"),
    _f("moving_status", 123, 1, "R"),
    _f("present_pwm", 124, 2, "R", signed=True, unit="1", scale=PWM_UNIT),
    _f("present_current", 126, 2, "R", signed=True, unit="A", scale=_CUR),
    _f("present_velocity", 128, 4, "R", signed=True, unit="rad/s", scale=_VEL),
    _f("present_position", 132, 4, "R", signed=True, unit="rad", scale=_POS, default=2048),
    _f("velocity_trajectory", 136, 4, "R", signed=True, unit="rad/s", scale=_VEL),
    _f("position_trajectory", 140, 4, "R", signed=True, unit="rad", scale=_POS, default=2048),
    _f("present_input_voltage", 144, 2, "R", unit="V", scale=VOLTAGE_UNIT_V, default=120),
    _f("present_temperature", 146, 1, "R", unit="degC", default=30),
)

#: Items by name.
BY_NAME: dict[str, Field] = {f.name: f for f in FIELDS}
#: Items by start address.
BY_ADDRESS: dict[int, Field] = {f.address: f for f in FIELDS}
#: Size of the modelled table, bytes (one past Present Temperature). Reads beyond it are refused.
TABLE_SIZE = FIELDS[-1].end

#: The contiguous block read every control cycle: Present Current (126, 2), Present Velocity
#: (128, 4), Present Position (132, 4).
STATE_BLOCK_ADDRESS = BY_NAME["present_current"].address
STATE_BLOCK_SIZE = BY_NAME["present_position"].end - STATE_BLOCK_ADDRESS


def field(name: str) -> Field:
    """The item called ``name``; ``ValueError`` lists the names."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise ValueError(f"no control-table item {name!r}; items: {', '.join(BY_NAME)}") from None


def fields_in(address: int, length: int) -> list[Field]:
    """The items overlapping ``[address, address + length)``, in address order."""
    end = address + length
    return [f for f in FIELDS if f.address < end and f.end > address]


def limit_range(f: Field, table: dict[str, int], mode: int) -> tuple[int, int] | None:
    """The raw range a goal item may take given the EEPROM limits in ``table`` (name -> raw) and
    the operating mode, or ``None`` when no limit applies (datasheet: Goal Position is bounded by
    Min/Max Position Limit in position mode only; Goal Current, Velocity and PWM by +-their
    limits)."""
    if f.limit is None:
        return None
    if f.limit == "position_limits":
        if mode == POSITION_MODE:
            return table["min_position_limit"], table["max_position_limit"]
        return EXTENDED_POSITION_RANGE
    bound = table[f.limit]
    return -bound, bound


def decode_hardware_error(status: int) -> tuple[str, ...]:
    """Names of the bits set in a Hardware Error Status value (unknown bits as ``bit N``)."""
    if not 0 <= status <= 255:
        raise ValueError(f"hardware error status must be one byte, got {status}")
    return tuple(HARDWARE_ERROR_BITS.get(b, f"bit {b}") for b in range(8) if status >> b & 1)


# --- SI conversions of the quantities the hand uses --------------------------------------------


def position_to_rad(raw: int) -> float:
    """Present/Goal Position units -> rad (datasheet 0.088 deg/unit, 4096/rev; 0 rad = raw 0)."""
    return BY_NAME["present_position"].to_si(raw)


def rad_to_position(rad: float) -> int:
    """rad -> Goal Position units (``ValueError`` beyond the extended-position range)."""
    return BY_NAME["goal_position"].from_si(rad)


def velocity_to_rad_s(raw: int) -> float:
    """Present Velocity units -> rad/s (datasheet 0.229 rpm/unit)."""
    return BY_NAME["present_velocity"].to_si(raw)


def rad_s_to_profile_velocity(rad_s: float) -> int:
    """rad/s -> Profile Velocity units (0 means "as fast as possible" on the servo)."""
    return BY_NAME["profile_velocity"].from_si(rad_s)


def current_to_a(raw: int) -> float:
    """Present/Goal Current units -> A (datasheet 2.69 mA/unit)."""
    return BY_NAME["present_current"].to_si(raw)


def a_to_current(amps: float) -> int:
    """A -> Goal Current units (``ValueError`` beyond the default Current Limit, 1193)."""
    return BY_NAME["goal_current"].from_si(amps)


def current_to_torque_nm(amps: float) -> float:
    """Output-shaft torque, N m, from motor current, A, through ServoSpec's torque constant
    (datasheet stall point 4.1 N m / 2.3 A; an assumption at low current, see the module)."""
    return amps * SPEC.torque_constant_nm_per_a


def torque_to_current_a(torque_nm: float) -> float:
    """Motor current, A, for an output torque, N m (inverse of :func:`current_to_torque_nm`)."""
    return torque_nm / SPEC.torque_constant_nm_per_a
