"""One emulated Dynamixel XM430-W350-R: its control table and the rules the servo applies to it
(EEPROM locked while the torque is on, the operating-mode change resets, ranges and limits,
read-only items, the Hardware Error Status alert, reboot, factory reset, clear).

It does not simulate physics: a plant reads :meth:`EmulatedServo.goals` and writes
:meth:`EmulatedServo.set_present` (control-table units, thread-safe, in the motor's own frame:
the servo applies Drive Mode's reverse bit and the Homing Offset between that frame and its
registers, and derives Present PWM, Overload and Realtime Tick from what the plant reports);
:meth:`EmulatedServo.step_default_plant` is a trivial plant so that a bus is usable alone. The
protocol operations (:meth:`~EmulatedServo.read`, :meth:`~EmulatedServo.write`, ...) return the
status packet's error field; :class:`real.emulator.servo_bus.EmulatedBus` puts them on the wire.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

from real import control_table as ct
from real import protocol as p


@dataclass(frozen=True)
class ServoGoals:
    """What the host asked of a servo, in control-table units (see :mod:`real.control_table`)."""

    mode: int
    torque_enabled: bool
    goal_position: int
    goal_velocity: int
    goal_current: int
    goal_pwm: int
    profile_velocity: int
    profile_acceleration: int


#: Bytes of the Factory Reset options that keep the ID (0x01) or the ID and the baud rate (0x02)
#: (e-manual); 0xFF resets everything.
_FACTORY_KEEP = {0xFF: (), 0x01: ("id",), 0x02: ("id", "baud_rate")}
#: Parameters of the Clear instruction that clear the multi-turn position (e-manual).
_CLEAR_MULTI_TURN = bytes([0x01, 0x44, 0x58, 0x4C, 0x22])
#: Bus Watchdog (98): its unit, s, and what it reads after expiring (-1: e-Manual, XM430).
WATCHDOG_UNIT_S = 0.020
WATCHDOG_ERROR_RAW = 0xFF
#: The goal items a Bus Watchdog Error makes read only (e-Manual, XM430 "Bus Watchdog").
WATCHDOG_GOALS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")
#: How long a rebooting servo is silent, s (assumption: the e-Manual says a servo does not answer
#: while it boots and gives no time; 0.3 s, well inside the 2 s ServoBus.reboot waits).
BOOT_S = 0.3
#: Overload (Hardware Error Status bit 5, in the default Shutdown mask) is "persistent load that
#: exceeds maximum output" (e-Manual, Shutdown): assumption, a load current of at least this
#: fraction of the stall current (2.3 A at 12 V, datasheet) held for :data:`OVERLOAD_S` s.
OVERLOAD_CURRENT_FRACTION = 0.9
OVERLOAD_S = 2.0
#: Homing Offset's valid range in (single-turn) position mode, units; beyond it the offset is
#: ignored (e-Manual, XM430 Homing Offset (20)).
HOMING_POSITION_MODE_RANGE = 1024


class EmulatedServo:
    """One XM430-W350-R's memory and semantics.

    ``dxl_id``: the ID register (``None``: set by the bus from its mapping, else 1).
    ``model_number`` / ``firmware_version``: what Ping and the table report (another model number
    lets a test check the host's model check). ``overrides``: initial raw values by item name,
    e.g. ``present_position=1000``; EEPROM items are taken as the factory state.
    """

    def __init__(self, dxl_id: int | None = None, *, model_number: int = ct.MODEL_NUMBER,
                 firmware_version: int = 48, **overrides: int) -> None:
        self._lock = threading.RLock()
        self._mem = bytearray(ct.TABLE_SIZE)
        self._model_number = int(model_number)
        self._firmware = int(firmware_version)
        if not 0 <= self._model_number <= 0xFFFF:
            raise ValueError(f"model number must be 0-65535, got {model_number}")
        if not 0 <= self._firmware <= 0xFF:
            raise ValueError(f"firmware version must be 0-255, got {firmware_version}")
        self._overrides = dict(overrides)
        for name in overrides:
            ct.field(name)  # ValueError on an unknown name
        self._factory(keep=())
        if dxl_id is not None:
            self.set_raw("id", dxl_id)
        self._registered: tuple[int, bytes] | None = None
        self._position_f = float(self.get("present_position"))
        self._t0 = time.monotonic()
        self._boot_until = 0.0
        self._loaded_since: float | None = None
        self._last_comm = self._t0  # the last instruction packet to this servo (Bus Watchdog)

    # raw access (no protocol rules: for plants, tests and the bus) -------------------------------

    def get(self, name: str) -> int:
        """Raw value of item ``name``."""
        f = ct.field(name)
        with self._lock:
            return f.decode(self._mem[f.address:f.end])

    def set_raw(self, name: str, raw: int) -> None:
        """Set item ``name`` to ``raw``, bypassing the protocol's rules (``ValueError`` if it does
        not fit the item's bytes)."""
        f = ct.field(name)
        data = f.encode(raw)
        with self._lock:
            self._mem[f.address:f.end] = data
            if name == "present_position":
                self._position_f = self._actual_position(float(raw))

    @property
    def dxl_id(self) -> int:
        return self.get("id")

    @property
    def model_number(self) -> int:
        return self._model_number

    @property
    def firmware_version(self) -> int:
        return self._firmware

    def memory(self) -> bytes:
        """A copy of the whole table."""
        with self._lock:
            return bytes(self._mem)

    # the plant hook ------------------------------------------------------------------------------

    def goals(self) -> ServoGoals:
        """The host's commands, control-table units in the motor's own frame (Drive Mode's
        reverse bit and the Homing Offset taken out), a thread-safe snapshot."""
        with self._lock:
            sign = self._direction
            return ServoGoals(
                mode=self.get("operating_mode"),
                torque_enabled=bool(self.get("torque_enable")),
                goal_position=round(self._actual_position(self.get("goal_position"))),
                goal_velocity=sign * self.get("goal_velocity"),
                goal_current=sign * self.get("goal_current"),
                goal_pwm=sign * self.get("goal_pwm"),
                profile_velocity=self.get("profile_velocity"),
                profile_acceleration=self.get("profile_acceleration"),
            )

    # the motor's frame and the registers' (e-Manual, XM430 Drive Mode (10), Homing Offset (20))
    @property
    def _direction(self) -> int:
        """-1 in Reverse Mode (Drive Mode bit 0): CW positive. The e-Manual's X430 page names
        Goal and Present Position as inverted; Velocity, Current and PWM are inverted here too
        (assumption, as the e-Manual says for the X540 and MX(2.0) series)."""
        return -1 if self.get("drive_mode") & 1 else 1

    def _homing(self) -> int:
        h = self.get("homing_offset")
        if self.get("operating_mode") == ct.POSITION_MODE and abs(h) > HOMING_POSITION_MODE_RANGE:
            return 0  # "any invalid Homing Offset values will be ignored" in position mode
        return h

    def _register_position(self, actual: float) -> float:
        """Present Position = Actual Position + Homing Offset, the actual position mirrored
        about 180 deg in Reverse Mode (assumption: 4096 - a, which keeps position mode's 0-4095;
        the offset's sign is not reversed, e-Manual)."""
        mirrored = 4096.0 - actual if self._direction < 0 else actual
        return mirrored + self._homing()

    def _actual_position(self, register: float) -> float:
        mirrored = register - self._homing()
        return 4096.0 - mirrored if self._direction < 0 else mirrored

    @property
    def booting(self) -> bool:
        """Whether the servo is still booting after a Reboot (silent: :data:`BOOT_S`)."""
        return time.monotonic() < self._boot_until

    def power_on(self) -> None:
        """What the servo does as it powers up where the plant put it: Goal Position := Present
        Position (as after its own reboot and factory reset), so torque-on alone does not move
        it."""
        with self._lock:
            self.set_raw("goal_position", self.get("present_position"))

    def _tick(self) -> None:
        """Realtime Tick (120): ms since power-on or reboot, wrapping at 32767."""
        self.set_raw("realtime_tick", int((time.monotonic() - self._t0) * 1e3) % 32768)

    def set_present(self, position: float, velocity: int, current: int,
                    now: float | None = None) -> None:
        """Set Present Position, Velocity and Current from the motor's own frame (control-table
        units; Drive Mode's reverse bit and the Homing Offset applied), Moving from the velocity
        against the Moving Threshold, Present PWM from the current and the speed (a DC motor at
        the datasheet's 12 V point: duty = I / I_stall + w / w_no_load, within PWM Limit), and
        Overload (bit 5) from a persistent stall-level current (:data:`OVERLOAD_S`). ``now``:
        monotonic s (default: now). ``ValueError`` if a value does not fit."""
        now = time.monotonic() if now is None else now
        with self._lock:
            sign = self._direction
            reg_p = round(self._register_position(float(position)))
            self.set_raw("present_position", reg_p)
            self._position_f = float(position)
            self.set_raw("present_velocity", sign * int(velocity))
            self.set_raw("present_current", sign * int(current))
            self.set_raw("position_trajectory", reg_p)
            self.set_raw("velocity_trajectory", sign * int(velocity))
            moving = abs(int(velocity)) > self.get("moving_threshold")
            self.set_raw("moving", int(moving))
            amps = ct.current_to_a(int(current))
            speed = int(velocity) * ct.SPEC.velocity_unit_rad_s
            duty = amps / ct.SPEC.stall_current_a + speed / ct.SPEC.no_load_speed_rad_s
            limit = self.get("pwm_limit")
            pwm = max(-limit, min(limit, round(duty / ct.PWM_UNIT)))
            torque = self.get("torque_enable")
            self.set_raw("present_pwm", sign * pwm if torque else 0)
            # (Realtime Tick is refreshed by the reads, the only way it is seen: not here, at
            # the plant's 240 Hz)
            loaded = torque and abs(amps) >= OVERLOAD_CURRENT_FRACTION * ct.SPEC.stall_current_a
            if not loaded:
                self._loaded_since = None
            elif self._loaded_since is None:
                self._loaded_since = now
            elif now - self._loaded_since >= OVERLOAD_S and not self.get(
                    "hardware_error_status") >> 5 & 1:
                self.inject_hardware_error(5)

    def step_default_plant(self, dt_s: float) -> None:
        """A trivial plant: torque off holds still; the position modes move towards Goal Position
        at the Profile Velocity (0 = the Velocity Limit); velocity mode turns at Goal Velocity;
        current mode holds its position (stalled) and reports Goal Current, at most the stall
        current; PWM mode holds still."""
        if dt_s < 0:
            raise ValueError(f"dt must be >= 0, got {dt_s}")
        with self._lock:
            g = self.goals()
            pos = self._position_f
            vel_units, cur = 0, 0
            if g.torque_enabled and g.mode in (ct.POSITION_MODE, ct.EXTENDED_POSITION_MODE,
                                               ct.CURRENT_BASED_POSITION_MODE):
                speed = g.profile_velocity or self.get("velocity_limit")
                max_step = speed * ct.SPEC.velocity_unit_rad_s * dt_s / ct.SPEC.position_unit_rad
                err = g.goal_position - pos
                step = max(-max_step, min(max_step, err))
                pos += step
                vel_units = round(math.copysign(speed, err)) if abs(err) > max_step else 0
                if g.mode == ct.CURRENT_BASED_POSITION_MODE:
                    cur = 0
            elif g.torque_enabled and g.mode == ct.VELOCITY_MODE:
                vel_units = g.goal_velocity
                pos += vel_units * ct.SPEC.velocity_unit_rad_s * dt_s / ct.SPEC.position_unit_rad
            elif g.torque_enabled and g.mode == ct.CURRENT_MODE:
                # held still: the current the motor gives at zero speed within PWM Limit
                cap = round(ct.SPEC.stall_current_a * self.get("pwm_limit") * ct.PWM_UNIT
                            / ct.BY_NAME["present_current"].scale)
                cur = max(-cap, min(cap, g.goal_current))
            lo, hi = ct.EXTENDED_POSITION_RANGE
            pos = min(max(pos, lo), hi)
            self.set_present(pos, vel_units, cur)
            if g.torque_enabled and g.mode == ct.PWM_MODE:
                self.set_raw("present_pwm", self._direction * g.goal_pwm)

    # faults --------------------------------------------------------------------------------------

    def inject_hardware_error(self, bit: int) -> None:
        """Set bit ``bit`` of Hardware Error Status (0 input voltage, 2 overheating, 3 encoder,
        4 electrical shock, 5 overload); a bit selected in Shutdown (63) turns the torque off."""
        if not 0 <= bit <= 7:
            raise ValueError(f"hardware error bit must be 0-7, got {bit}")
        with self._lock:
            self.set_raw("hardware_error_status", self.get("hardware_error_status") | 1 << bit)
            if self.get("shutdown") >> bit & 1:
                self.set_raw("torque_enable", 0)

    @property
    def alert(self) -> bool:
        """Whether status packets carry the Alert bit (a Hardware Error Status bit is set)."""
        return self.get("hardware_error_status") != 0

    def status_error(self, code: int = 0) -> int:
        """A status packet's error field: error number ``code`` (0: none), with the Alert bit
        while a Hardware Error Status bit is set."""
        return code | (p.ERR_ALERT if self.alert else 0)

    @property
    def has_registered(self) -> bool:
        """Whether a Reg Write waits for an Action."""
        with self._lock:
            return self._registered is not None

    # protocol operations (return the status packet's error field) -------------------------------

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """(error field, data) of a Read. Gaps between items read as 0; beyond the modelled
        table (148 bytes) is an Access error; a zero length is a Data Length error."""
        with self._lock:
            if length <= 0:
                return self.status_error(p.ERR_DATA_LENGTH), b""
            if address < 0 or address + length > ct.TABLE_SIZE:
                return self.status_error(p.ERR_ACCESS), b""
            self._tick()
            return self.status_error(), bytes(self._mem[address:address + length])

    def check_write(self, address: int, data: bytes) -> int:
        """The error number a Write of ``data`` at ``address`` would get (0 if accepted), no
        side effect. Order: coverage (Access / Data Length), EEPROM lock (Access), each item's
        range (Data Range), goals against their limits (Data Limit)."""
        with self._lock:
            n = len(data)
            if n == 0:
                return p.ERR_DATA_LENGTH
            if address < 0 or address + n > ct.TABLE_SIZE:
                return p.ERR_ACCESS
            items = ct.fields_in(address, n)
            if not items:
                return p.ERR_ACCESS
            for f in items:
                if f.address < address or f.end > address + n:
                    return p.ERR_DATA_LENGTH
                if not f.writable:
                    return p.ERR_ACCESS
            if self.get("torque_enable") and any(f.area == "EEPROM" for f in items):
                return p.ERR_ACCESS
            values = {f.name: f.decode(data[f.address - address:f.end - address]) for f in items}
            if self.watchdog_expired and any(f.name in WATCHDOG_GOALS for f in items):
                return p.ERR_DATA_RANGE  # Bus Watchdog Error: the goals are read only
            for f in items:
                if not f.in_range(values[f.name]):
                    return p.ERR_DATA_RANGE
            table = {name: values.get(name, self.get(name)) for name in
                     ("min_position_limit", "max_position_limit", "current_limit",
                      "velocity_limit", "pwm_limit")}
            mode = values.get("operating_mode", self.get("operating_mode"))
            for f in items:
                rng = ct.limit_range(f, table, mode)
                if rng is not None and not rng[0] <= values[f.name] <= rng[1]:
                    return p.ERR_DATA_LIMIT
            return 0

    # Bus Watchdog (98): e-Manual, XM430 control table ----------------------------------------

    @property
    def watchdog_expired(self) -> bool:
        """Bus Watchdog Error: Bus Watchdog reads -1 (0xFF) until 0 is written."""
        return self.get("bus_watchdog") == WATCHDOG_ERROR_RAW

    def note_communication(self, now: float) -> None:
        """An instruction packet reached this servo (its ID, or broadcast) at ``now``."""
        self._last_comm = now

    def check_watchdog(self, now: float) -> None:
        """With the torque on and Bus Watchdog 1-127 (x 20 ms), a longer silence expires it:
        the servo stops (Goal Position := Present Position, Goal Velocity and Current 0) and
        Bus Watchdog reads -1; the goal items then refuse writes (Data Range) until a 0 is
        written to Bus Watchdog."""
        with self._lock:
            units = self.get("bus_watchdog")
            if not (1 <= units <= 127 and self.get("torque_enable")):
                return
            if now - self._last_comm <= units * WATCHDOG_UNIT_S:
                return
            self._mem[ct.BY_NAME["bus_watchdog"].address] = WATCHDOG_ERROR_RAW
            self.set_raw("goal_position", self.get("present_position"))
            self.set_raw("goal_velocity", 0)
            self.set_raw("goal_current", 0)

    def write(self, address: int, data: bytes) -> int:
        """Apply a Write (all or nothing) and return the status error field."""
        data = bytes(data)
        with self._lock:
            code = self.check_write(address, data)
            if code:
                return self.status_error(code)
            old_mode = self.get("operating_mode")
            items = ct.fields_in(address, len(data))
            for f in items:
                value = f.decode(data[f.address - address:f.end - address])
                if f.name == "torque_enable" and value and self._shutdown_latched():
                    continue  # assumption: torque stays off until a reboot clears the error
                self._mem[f.address:f.end] = f.encode(value)
            if self.get("operating_mode") != old_mode:
                self._mode_changed()
            return self.status_error()

    def _shutdown_latched(self) -> bool:
        return bool(self.get("hardware_error_status") & self.get("shutdown"))

    def _mode_changed(self) -> None:
        # brief/e-manual: a new Operating Mode resets the profile and the goal PWM/current.
        self.set_raw("profile_velocity", 0)
        self.set_raw("profile_acceleration", 0)
        self.set_raw("goal_pwm", self.get("pwm_limit"))
        self.set_raw("goal_current", self.get("current_limit"))
        self.set_raw("goal_velocity", 0)

    def reg_write(self, address: int, data: bytes) -> int:
        """Register a Write for a later Action (checked now; Registered Instruction = 1)."""
        data = bytes(data)
        with self._lock:
            code = self.check_write(address, data)
            if not code:
                self._registered = (address, data)
                self.set_raw("registered_instruction", 1)
            return self.status_error(code)

    def action(self) -> int:
        """Run the registered Write; Instruction Error when none is registered (e-Manual,
        Protocol 2.0 error table: "Action has been used without Reg Write")."""
        with self._lock:
            if self._registered is None:
                return self.status_error(p.ERR_INSTRUCTION)
            address, data = self._registered
            self._registered = None
            self.set_raw("registered_instruction", 0)
            return self.write(address, data)

    def reboot(self) -> None:
        """Reboot: RAM back to its defaults (torque off, hardware errors cleared), EEPROM and the
        present position kept, Goal Position = Present Position; silent while it boots
        (:data:`BOOT_S`), its Realtime Tick from 0 again."""
        with self._lock:
            keep = self._position_f
            for f in ct.FIELDS:
                if f.area == "RAM" and f.writable or f.name in ("hardware_error_status",
                                                                "registered_instruction",
                                                                "moving", "moving_status"):
                    self.set_raw(f.name, self._initial(f))
            self.set_raw("goal_pwm", self.get("pwm_limit"))
            self.set_raw("goal_current", self.get("current_limit"))
            self._t0 = time.monotonic()
            self._boot_until = self._t0 + BOOT_S
            self._loaded_since = None
            self.set_present(keep, 0, 0)
            self.power_on()
            self._registered = None

    def factory_reset(self, option: int) -> int:
        """Factory Reset with option 0xFF (all), 0x01 (keep ID) or 0x02 (keep ID and baud);
        refused (Access) with the torque on, Data Range for another option."""
        with self._lock:
            if option not in _FACTORY_KEEP:
                return self.status_error(p.ERR_DATA_RANGE)
            if self.get("torque_enable"):
                return self.status_error(p.ERR_ACCESS)
            self._factory(keep=_FACTORY_KEEP[option])
            return self.status_error()

    def clear(self, params: bytes) -> int:
        """Clear: with the multi-turn key, Present Position back within one turn, only while the
        servo is stopped (e-Manual, Protocol 2.0 "Clear": Result Fail "if DYNAMIXEL is in
        motion", whatever the torque); other parameters are a Data Range error."""
        with self._lock:
            if bytes(params) != _CLEAR_MULTI_TURN:
                return self.status_error(p.ERR_DATA_RANGE)
            if self.get("moving"):
                return self.status_error(p.ERR_RESULT_FAIL)
            pos = self.get("present_position") % 4096
            self.set_present(self._actual_position(pos), 0, 0)
            self.set_raw("goal_position", pos)
            return self.status_error()

    def _initial(self, f: ct.Field) -> int:
        if f.name == "model_number":
            return self._model_number
        if f.name == "firmware_version":
            return self._firmware
        return int(self._overrides.get(f.name, f.default))

    def _factory(self, keep: tuple[str, ...]) -> None:
        with self._lock:
            kept = {name: self.get(name) for name in keep}
            present = self.get("present_position") if any(self._mem) else None
            for f in ct.FIELDS:
                self.set_raw(f.name, self._initial(f))
            for name, value in kept.items():
                self.set_raw(name, value)
            if present is not None:
                self.set_raw("present_position", present)
            self.set_raw("position_trajectory", self.get("present_position"))
            self.set_raw("goal_position", self.get("present_position"))

