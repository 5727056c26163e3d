"""An emulated Dynamixel XM430-W350-R bus on a pseudo-terminal, for testing the host side through
the real dynamixel_sdk.

* :class:`EmulatedServo`: one servo's control table and its rules (EEPROM locked while the torque
  is on, the operating-mode change resets, ranges and limits, read-only items, the Hardware
  Error Status alert, reboot). It does not simulate physics: a plant reads :meth:`goals` and
  writes :meth:`set_present` (control-table units, thread-safe); :meth:`step_default_plant` is a
  trivial plant so that a bus is usable alone.
* :class:`EmulatedBus`: several servos answering Protocol 2.0 on the master side of a pty in a
  background thread; :meth:`EmulatedBus.start` returns the slave path (``/dev/pts/N``) for the
  SDK. Faults (:class:`FaultSpec`) are injected from an explicit seeded numpy Generator.

The emulator parses instruction packets by their LENGTH field (dynamixel_sdk 4.1.0 does not stuff
them) and still accepts correctly stuffed packets from other hosts; its status packets are
stuffed as the protocol says. Nothing listens on a network.
"""

from __future__ import annotations

import collections
import math
import os
import re
import select
import sys
import threading
import time
import tty
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from real import control_table as ct
from real import protocol as p

# --- one servo -----------------------------------------------------------------------------------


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
                self._position_f = float(raw)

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
        """The host's commands, control-table units (thread-safe snapshot)."""
        with self._lock:
            return ServoGoals(
                mode=self.get("operating_mode"),
                torque_enabled=bool(self.get("torque_enable")),
                goal_position=self.get("goal_position"),
                goal_velocity=self.get("goal_velocity"),
                goal_current=self.get("goal_current"),
                goal_pwm=self.get("goal_pwm"),
                profile_velocity=self.get("profile_velocity"),
                profile_acceleration=self.get("profile_acceleration"),
            )

    def set_present(self, position: int, velocity: int, current: int) -> None:
        """Set Present Position, Velocity and Current (control-table units), and Moving from the
        velocity against the Moving Threshold. ``ValueError`` if a value does not fit."""
        with self._lock:
            self.set_raw("present_position", int(position))
            self.set_raw("present_velocity", int(velocity))
            self.set_raw("present_current", int(current))
            self.set_raw("position_trajectory", int(position))
            self.set_raw("velocity_trajectory", int(velocity))
            moving = abs(int(velocity)) > self.get("moving_threshold")
            self.set_raw("moving", int(moving))

    def step_default_plant(self, dt_s: float) -> None:
        """A trivial plant: torque off holds still; the position modes move towards Goal Position
        at the Profile Velocity (0 = the Velocity Limit); velocity mode turns at Goal Velocity;
        current mode holds its position and reports Goal Current; PWM mode holds still."""
        if dt_s < 0:
            raise ValueError(f"dt must be >= 0, got {dt_s}")
        with self._lock:
            g = self.goals()
            self.set_raw("realtime_tick", int((time.monotonic() - self._t0) * 1e3) % 32768)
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
                cur = g.goal_current
            lo, hi = ct.EXTENDED_POSITION_RANGE
            pos = min(max(pos, lo), hi)
            self.set_present(round(pos), vel_units, cur)
            self._position_f = pos
            self.set_raw("present_pwm", g.goal_pwm if g.torque_enabled
                         and g.mode == ct.PWM_MODE else 0)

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

    def _status_error(self, code: int = 0) -> int:
        return code | (p.ERR_ALERT if self.alert else 0)

    # protocol operations (return the status packet's error field) -------------------------------

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """(error field, data) of a Read. Gaps between items read as 0; beyond the modelled
        table (148 bytes) is an Access error; a zero length is a Data Length error."""
        with self._lock:
            if length <= 0:
                return self._status_error(p.ERR_DATA_LENGTH), b""
            if address < 0 or address + length > ct.TABLE_SIZE:
                return self._status_error(p.ERR_ACCESS), b""
            return self._status_error(), bytes(self._mem[address:address + length])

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

    def write(self, address: int, data: bytes) -> int:
        """Apply a Write (all or nothing) and return the status error field."""
        data = bytes(data)
        with self._lock:
            code = self.check_write(address, data)
            if code:
                return self._status_error(code)
            old_mode = self.get("operating_mode")
            items = ct.fields_in(address, len(data))
            for f in items:
                value = f.decode(data[f.address - address:f.end - address])
                if f.name == "torque_enable" and value and self._shutdown_latched():
                    continue  # assumption: torque stays off until a reboot clears the error
                self._mem[f.address:f.end] = f.encode(value)
            if self.get("operating_mode") != old_mode:
                self._mode_changed()
            return self._status_error()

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
            if code:
                return self._status_error(code)
            self._registered = (address, data)
            self.set_raw("registered_instruction", 1)
            return self._status_error()

    def action(self) -> int:
        """Run the registered Write, if any (Result Fail when none is registered)."""
        with self._lock:
            if self._registered is None:
                return self._status_error(p.ERR_RESULT_FAIL)
            address, data = self._registered
            self._registered = None
            self.set_raw("registered_instruction", 0)
            return self.write(address, data)

    def reboot(self) -> None:
        """Reboot: RAM back to its defaults (torque off, hardware errors cleared), EEPROM and the
        present position kept, Goal Position = Present Position."""
        with self._lock:
            keep = self.get("present_position")
            for f in ct.FIELDS:
                if f.area == "RAM" and f.writable or f.name in ("hardware_error_status",
                                                                "registered_instruction",
                                                                "moving", "moving_status"):
                    self.set_raw(f.name, self._initial(f))
            self.set_raw("goal_pwm", self.get("pwm_limit"))
            self.set_raw("goal_current", self.get("current_limit"))
            self.set_present(keep, 0, 0)
            self.set_raw("goal_position", keep)
            self._registered = None

    def factory_reset(self, option: int) -> int:
        """Factory Reset with option 0xFF (all), 0x01 (keep ID) or 0x02 (keep ID and baud);
        refused (Access) with the torque on, Data Range for another option."""
        with self._lock:
            if option not in _FACTORY_KEEP:
                return self._status_error(p.ERR_DATA_RANGE)
            if self.get("torque_enable"):
                return self._status_error(p.ERR_ACCESS)
            self._factory(keep=_FACTORY_KEEP[option])
            return self._status_error()

    def clear(self, params: bytes) -> int:
        """Clear: with the multi-turn key, Present Position back within one turn (torque off
        only: Result Fail otherwise); other parameters are a Data Range error."""
        with self._lock:
            if bytes(params) != _CLEAR_MULTI_TURN:
                return self._status_error(p.ERR_DATA_RANGE)
            if self.get("torque_enable"):
                return self._status_error(p.ERR_RESULT_FAIL)
            pos = self.get("present_position") % 4096
            self.set_present(pos, 0, 0)
            self.set_raw("goal_position", pos)
            return self._status_error()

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


# --- faults --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HardwareErrorAt:
    """Set Hardware Error Status bit ``bit`` on servo ``dxl_id`` (``None``: every servo) at
    ``at_s`` seconds after the bus started."""

    bit: int
    at_s: float
    dxl_id: int | None = None


@dataclass(frozen=True)
class FaultSpec:
    """Faults an :class:`EmulatedBus` injects. The string grammar (:meth:`parse`)::

        spec  := "" | item ("," item)*
        item  := "drop=" P            each status packet is not sent, probability P
               | "crc=" P             each status packet goes out with a wrong CRC, probability P
               | "noise=" P           1-8 random bytes precede a status packet, probability P
               | "hw_error=" [ID ":"] BIT "@" T
                                      Hardware Error Status bit BIT (0-7) set at T s on servo ID
                                      (every servo without ID)
               | "mute=" ID "@" T     servo ID stops answering at T s (a cable pulled)
               | "vanish@" T          the pty master closes at T s: the host sees an I/O error

    P in [0, 1]; T in seconds (>= 0) since :meth:`EmulatedBus.start`; ID 0-252. Items may repeat
    (hw_error, mute); spaces around items are ignored. Example:
    ``"drop=0.01,crc=0.005,hw_error=2@5.0,vanish@10.0"`` (bit 2 = overheating on every servo).
    """

    drop: float = 0.0
    crc: float = 0.0
    noise: float = 0.0
    hw_errors: tuple[HardwareErrorAt, ...] = ()
    mute: tuple[tuple[int, float], ...] = ()
    vanish_at_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("drop", "crc", "noise"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise ValueError(f"fault {name}={v!r}: a probability must be in [0, 1]")
        for h in self.hw_errors:
            if not 0 <= h.bit <= 7:
                raise ValueError(f"fault hw_error bit {h.bit}: must be 0-7")
            if not h.at_s >= 0:
                raise ValueError(f"fault hw_error time {h.at_s}: must be >= 0 s")
            if h.dxl_id is not None and not 0 <= h.dxl_id <= p.MAX_ID:
                raise ValueError(f"fault hw_error ID {h.dxl_id}: must be 0-{p.MAX_ID}")
        for dxl_id, at_s in self.mute:
            if not 0 <= dxl_id <= p.MAX_ID or not at_s >= 0:
                raise ValueError(f"fault mute={dxl_id}@{at_s}: ID 0-{p.MAX_ID}, time >= 0 s")
        if self.vanish_at_s is not None and not self.vanish_at_s >= 0:
            raise ValueError(f"fault vanish@{self.vanish_at_s}: time must be >= 0 s")

    @property
    def random(self) -> bool:
        """Whether the faults need a random generator."""
        return self.drop > 0 or self.crc > 0 or self.noise > 0

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """A spec from the grammar above; ``ValueError`` names the bad item."""
        kw: dict = {"hw_errors": [], "mute": []}
        for raw in text.split(","):
            item = raw.strip()
            if not item:
                if text.strip():
                    raise ValueError(f"fault spec {text!r}: empty item")
                continue
            try:
                if m := re.fullmatch(r"(drop|crc|noise)=([0-9.eE+-]+)", item):
                    if m[1] in kw:
                        raise ValueError("given twice")
                    kw[m[1]] = float(m[2])
                elif m := re.fullmatch(r"hw_error=(?:(\d+):)?(\d+)@([0-9.eE+-]+)", item):
                    kw["hw_errors"].append(HardwareErrorAt(
                        bit=int(m[2]), at_s=float(m[3]),
                        dxl_id=None if m[1] is None else int(m[1])))
                elif m := re.fullmatch(r"mute=(\d+)@([0-9.eE+-]+)", item):
                    kw["mute"].append((int(m[1]), float(m[2])))
                elif m := re.fullmatch(r"vanish@([0-9.eE+-]+)", item):
                    if "vanish_at_s" in kw:
                        raise ValueError("given twice")
                    kw["vanish_at_s"] = float(m[1])
                else:
                    raise ValueError("expected drop=P, crc=P, noise=P, hw_error=[ID:]BIT@T, "
                                     "mute=ID@T or vanish@T")
            except ValueError as exc:
                raise ValueError(f"fault spec item {item!r}: {exc}") from None
        kw["hw_errors"] = tuple(kw["hw_errors"])
        kw["mute"] = tuple(kw["mute"])
        return cls(**kw)

    def __str__(self) -> str:
        items = [f"{n}={getattr(self, n):g}" for n in ("drop", "crc", "noise") if getattr(self, n)]
        items += [f"hw_error={'' if h.dxl_id is None else f'{h.dxl_id}:'}{h.bit}@{h.at_s:g}"
                  for h in self.hw_errors]
        items += [f"mute={i}@{t:g}" for i, t in self.mute]
        if self.vanish_at_s is not None:
            items.append(f"vanish@{self.vanish_at_s:g}")
        return ",".join(items)


# --- the bus -------------------------------------------------------------------------------------


class EmulatedBus:
    """Servos answering Protocol 2.0 on a pseudo-terminal, in a background thread.

    ``servos``: ``{id: EmulatedServo}`` (the servo's ID register is set to the key) or servos
    with their IDs set. ``faults``: a :class:`FaultSpec` or its string. ``rng``: the explicit
    seeded generator the random faults draw from (required when any is non-zero).
    ``default_plant``: step :meth:`EmulatedServo.step_default_plant` every ``period_s``; set
    False when an outside plant calls ``set_present``. ``return_delay``: wait each servo's
    Return Delay Time (2 us/unit) before its status packet.

    ``switch_interval_s``: while running, the interpreter's thread switch interval
    (``sys.setswitchinterval``; restored by :meth:`stop`). The SDK polls the port in a busy
    loop in the host's thread; with CPython's default 5 ms the emulator thread can wait that
    long for the GIL, longer than the SDK's 4 ms reply window at LATENCY_TIMER = 1. ``None``
    leaves the interval alone (an emulator in another process does not need it).

    ``counts``: instructions received by name (``"read"``, ``"sync_write"``, ...; ``"bad_crc"``
    for packets whose CRC failed). ``injected``: faults applied by kind.
    """

    def __init__(self, servos: Mapping[int, EmulatedServo] | Iterable[EmulatedServo], *,
                 faults: FaultSpec | str | None = None, rng: np.random.Generator | None = None,
                 default_plant: bool = True, return_delay: bool = True,
                 period_s: float = 0.002, switch_interval_s: float | None = 5e-5) -> None:
        if isinstance(servos, Mapping):
            items = list(servos.items())
            for dxl_id, servo in items:
                if not isinstance(servo, EmulatedServo):
                    raise ValueError(f"servo {dxl_id}: expected an EmulatedServo")
                if not 0 <= dxl_id <= p.MAX_ID:
                    raise ValueError(f"servo ID {dxl_id} must be 0-{p.MAX_ID}")
                servo.set_raw("id", dxl_id)
            self._servos = [s for _, s in items]
        else:
            self._servos = list(servos)
        ids = [s.dxl_id for s in self._servos]
        if len(set(ids)) != len(ids):
            raise ValueError(f"servo IDs must be unique, got {ids}")
        if isinstance(faults, str):
            faults = FaultSpec.parse(faults)
        self.faults = faults or FaultSpec()
        if self.faults.random and not isinstance(rng, np.random.Generator):
            raise ValueError("random faults need rng=np.random.default_rng(seed)")
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if switch_interval_s is not None and not switch_interval_s > 0:
            raise ValueError(f"switch_interval_s must be > 0 or None, got {switch_interval_s}")
        self.switch_interval_s = switch_interval_s
        self._saved_interval: float | None = None
        self._rng = rng
        self._plant_lock = threading.Lock()
        self._default_plant = bool(default_plant)
        self.return_delay = return_delay
        self.period_s = period_s
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()
        self._injected: collections.Counter[str] = collections.Counter()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._master: int | None = None
        self._slave: int | None = None
        self._path: str | None = None
        self._muted: set[int] = set()
        self._t_start = 0.0
        self.vanished = False
        self.error: BaseException | None = None
        #: The last received packets as sent (raw bytes, CRC failures included), oldest first.
        self.history: collections.deque[bytes] = collections.deque(maxlen=256)

    # public --------------------------------------------------------------------------------------

    @property
    def default_plant(self) -> bool:
        """Whether the bus steps the trivial plant. Setting it False waits for a step in
        progress, so that a following ``set_present`` is not overwritten."""
        return self._default_plant

    @default_plant.setter
    def default_plant(self, on: bool) -> None:
        with self._plant_lock:
            self._default_plant = bool(on)

    @property
    def servos(self) -> dict[int, EmulatedServo]:
        """Servos by their present ID register."""
        return {s.dxl_id: s for s in self._servos}

    def servo(self, dxl_id: int) -> EmulatedServo:
        try:
            return self.servos[dxl_id]
        except KeyError:
            raise ValueError(f"no emulated servo with ID {dxl_id}") from None

    @property
    def counts(self) -> dict[str, int]:
        """Instructions received so far, by name (a copy)."""
        with self._lock:
            return dict(self._counts)

    @property
    def injected(self) -> dict[str, int]:
        """Faults applied so far, by kind (a copy)."""
        with self._lock:
            return dict(self._injected)

    @property
    def writes_received(self) -> int:
        """How many instructions that change servo memory or state were received."""
        names = {p.INSTRUCTION_NAMES[i] for i in p.WRITE_INSTRUCTIONS}
        with self._lock:
            return sum(n for k, n in self._counts.items() if k in names)

    def reset_counts(self) -> None:
        with self._lock:
            self._counts.clear()
            self._injected.clear()

    @property
    def port(self) -> str | None:
        """The slave path while running."""
        return self._path

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> str:
        """Open the pty, start answering and return the slave path (``/dev/pts/N``)."""
        if self._thread is not None:
            raise RuntimeError("EmulatedBus already started")
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._path = os.ttyname(slave)
        self._t_start = time.monotonic()
        self._stop.clear()
        if self.switch_interval_s is not None:
            self._saved_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
        self._thread = threading.Thread(target=self._run, name="EmulatedBus", daemon=True)
        self._thread.start()
        return self._path

    def stop(self) -> None:
        """Stop the thread and close the pty (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._close_fds()
        if self._saved_interval is not None:
            sys.setswitchinterval(self._saved_interval)
            self._saved_interval = None

    def __enter__(self) -> EmulatedBus:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def vanish(self) -> None:
        """Close the pty master now (the host's next read or write fails with EIO)."""
        self.vanished = True
        self._close_fds()

    # the loop ------------------------------------------------------------------------------------

    def _close_fds(self) -> None:
        with self._lock:
            for name in ("_master", "_slave"):
                fd = getattr(self, name)
                if fd is not None:
                    setattr(self, name, None)
                    try:
                        os.close(fd)
                    except OSError:
                        pass

    def _run(self) -> None:
        parser = p.PacketParser()
        last = time.monotonic()
        pending_hw = list(self.faults.hw_errors)
        pending_mute = list(self.faults.mute)
        try:
            while not self._stop.is_set():
                master = self._master
                if master is None:
                    return
                data = b""
                try:
                    ready, _, _ = select.select([master], [], [], self.period_s)
                    if ready:
                        data = os.read(master, 4096)
                except (OSError, ValueError):
                    if self._master is None:
                        return
                    raise
                now = time.monotonic()
                t = now - self._t_start
                for h in [h for h in pending_hw if t >= h.at_s]:
                    pending_hw.remove(h)
                    for s in self._servos:
                        if h.dxl_id is None or s.dxl_id == h.dxl_id:
                            s.inject_hardware_error(h.bit)
                    self._inject("hw_error")
                for m in [m for m in pending_mute if t >= m[1]]:
                    pending_mute.remove(m)
                    self._muted.add(m[0])
                    self._inject("mute")
                if self.faults.vanish_at_s is not None and t >= self.faults.vanish_at_s:
                    self._inject("vanish")
                    self.vanish()
                    return
                for pkt in parser.feed(data, now):
                    self._handle(pkt)
                with self._plant_lock:
                    if self._default_plant:
                        for s in self._servos:
                            s.step_default_plant(now - last)
                last = now
        except BaseException as exc:  # kept for the test to see; the host sees no reply
            self.error = exc

    def _inject(self, kind: str) -> None:
        with self._lock:
            self._injected[kind] += 1

    def _count(self, name: str) -> None:
        with self._lock:
            self._counts[name] += 1

    def _send(self, servo: EmulatedServo | None, packet: bytes, *, faults: bool = True) -> None:
        """Write one status packet (or a fast-read packet) after the return delay, with faults."""
        if servo is not None and servo.dxl_id in self._muted:
            return
        if self.return_delay and servo is not None:
            delay = servo.get("return_delay_time") * ct.RETURN_DELAY_UNIT_S
            if delay > 0:  # spin: a sleeping thread can wake milliseconds late on a busy host
                end = time.perf_counter() + delay
                while time.perf_counter() < end:
                    pass
        if faults and self._rng is not None:
            if self.faults.drop and self._rng.random() < self.faults.drop:
                self._inject("drop")
                return
            if self.faults.crc and self._rng.random() < self.faults.crc:
                self._inject("crc")
                packet = p.corrupt_crc(packet)
            if self.faults.noise and self._rng.random() < self.faults.noise:
                self._inject("noise")
                n = int(self._rng.integers(1, 9))
                packet = self._rng.integers(0, 256, n, dtype=np.uint8).tobytes() + packet
        self._write(packet)

    def _write(self, data: bytes) -> None:
        master = self._master
        if master is None:
            return
        view = memoryview(data)
        deadline = time.monotonic() + 0.1
        while view:
            try:
                n = os.write(master, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    self._inject("overflow")
                    return
                time.sleep(1e-4)
            except OSError:
                return

    def _reply(self, servo: EmulatedServo, error: int, params: bytes = b"", *,
               level: int = 2) -> None:
        """A status packet if the servo's Status Return Level allows (0 ping only, 1 + reads,
        2 all)."""
        if servo.get("status_return_level") >= level:
            self._send(servo, p.status_packet(servo.dxl_id, error, params))

    def _targets(self, dxl_id: int) -> list[EmulatedServo]:
        if dxl_id == p.BROADCAST_ID:
            return sorted(self._servos, key=lambda s: s.dxl_id)
        return [s for s in self._servos if s.dxl_id == dxl_id]

    def _handle(self, pkt: p.Packet | p.BadPacket) -> None:
        self.history.append(pkt.raw)
        if isinstance(pkt, p.BadPacket):
            self._count("bad_crc")
            level = {p.PING: 0, p.READ: 1}.get(pkt.instruction, 2)
            for s in self._targets(pkt.dxl_id):
                if pkt.dxl_id != p.BROADCAST_ID:
                    self._reply(s, s._status_error(p.ERR_CRC), level=level)
            return
        self._count(pkt.name)
        params = self._choose_params(pkt)
        inst, dxl_id = pkt.instruction, pkt.dxl_id
        broadcast = dxl_id == p.BROADCAST_ID
        if inst == p.PING:
            for s in self._targets(dxl_id):
                self._send(s, p.status_packet(s.dxl_id, s._status_error(), bytes(
                    [s.model_number & 0xFF, s.model_number >> 8, s.firmware_version])))
        elif inst == p.READ:
            for s in ([] if broadcast else self._targets(dxl_id)):
                if len(params) != 4:
                    self._reply(s, s._status_error(p.ERR_DATA_LENGTH), level=1)
                    continue
                addr, length = _u16(params, 0), _u16(params, 2)
                err, data = s.read(addr, length)
                self._reply(s, err, data, level=1)
        elif inst in (p.WRITE, p.REG_WRITE):
            for s in self._targets(dxl_id):
                if len(params) < 3:
                    err = s._status_error(p.ERR_DATA_LENGTH)
                else:
                    fn = s.write if inst == p.WRITE else s.reg_write
                    err = fn(_u16(params, 0), params[2:])
                if not broadcast:
                    self._reply(s, err)
        elif inst == p.ACTION:
            for s in self._targets(dxl_id):
                err = s.action() if s._registered is not None or not broadcast else 0
                if not broadcast:
                    self._reply(s, err)
        elif inst == p.REBOOT:
            for s in self._targets(dxl_id):
                if not broadcast:
                    self._reply(s, s._status_error())
                s.reboot()
        elif inst == p.FACTORY_RESET:
            for s in self._targets(dxl_id):
                err = (s.factory_reset(params[0]) if len(params) == 1
                       else s._status_error(p.ERR_DATA_LENGTH))
                if not broadcast:
                    self._reply(s, err)
        elif inst == p.CLEAR:
            for s in self._targets(dxl_id):
                err = s.clear(params)
                if not broadcast:
                    self._reply(s, err)
        elif inst in (p.SYNC_READ, p.FAST_SYNC_READ):
            if not broadcast or len(params) < 5:
                return
            addr, length = _u16(params, 0), _u16(params, 2)
            wanted = list(params[4:])
            if inst == p.SYNC_READ:
                for i in wanted:
                    for s in self._targets(i):
                        err, data = s.read(addr, length)
                        self._reply(s, err, data, level=1)
            else:
                self._fast_read([(i, addr, length) for i in wanted])
        elif inst in (p.BULK_READ, p.FAST_BULK_READ):
            if not broadcast or len(params) % 5 or not params:
                return
            entries = [(params[k], _u16(params, k + 1), _u16(params, k + 3))
                       for k in range(0, len(params), 5)]
            if inst == p.BULK_READ:
                for i, addr, length in entries:
                    for s in self._targets(i):
                        err, data = s.read(addr, length)
                        self._reply(s, err, data, level=1)
            else:
                self._fast_read(entries)
        elif inst == p.SYNC_WRITE:
            if not broadcast or len(params) < 4:
                return
            addr, length = _u16(params, 0), _u16(params, 2)
            body = params[4:]
            if length == 0 or len(body) % (length + 1):
                return
            for k in range(0, len(body), length + 1):
                for s in self._targets(body[k]):
                    s.write(addr, body[k + 1:k + 1 + length])
        elif inst == p.BULK_WRITE:
            if not broadcast:
                return
            for i, addr, data in _bulk_write_entries(params) or []:
                for s in self._targets(i):
                    s.write(addr, data)
        elif inst == p.STATUS:
            return  # another device's status packet: not for us
        else:
            for s in ([] if broadcast else self._targets(dxl_id)):
                self._reply(s, s._status_error(p.ERR_INSTRUCTION))

    def _fast_read(self, entries: list[tuple[int, int, int]]) -> None:
        """Fast Sync/Bulk Read: one packet from ID 0xFE, per servo ERR ID DATA CRC, where each CRC
        is the running CRC from the header to that servo's data (the last one is the packet's
        CRC). A missing or muted servo truncates the packet. Not stuffed (the SDK does not
        unstuff fast replies; see docs/dynamixel.md)."""
        length = 1 + sum(n + 4 for _, _, n in entries)
        out = bytearray(p.HEADER + bytes([p.BROADCAST_ID, length & 0xFF, length >> 8, p.STATUS]))
        complete = True
        for dxl_id, addr, n in entries:
            found = self._targets(dxl_id)
            if not found or dxl_id in self._muted:
                complete = False
                break
            s = found[0]
            err, data = s.read(addr, n)
            if len(data) != n:
                data = data.ljust(n, b"\0")
            out += bytes([err, dxl_id]) + data
            crc = p.crc16(out)
            out += bytes([crc & 0xFF, crc >> 8])
        self._send(found[0] if complete and entries else None, bytes(out), faults=complete)

    def _choose_params(self, pkt: p.Packet) -> bytes:
        """The reading of the parameters that fits the instruction: unstuffed first (protocol),
        then as received (dynamixel_sdk 4.1.0 does not stuff)."""
        cands = pkt.param_candidates()
        if len(cands) == 1:
            return cands[0]
        for c in cands:
            if self._structure_ok(pkt, c):
                return c
        return cands[0]

    def _structure_ok(self, pkt: p.Packet, params: bytes) -> bool:
        inst = pkt.instruction
        if inst in (p.PING, p.ACTION, p.REBOOT):
            return not params
        if inst == p.READ:
            return len(params) == 4
        if inst in (p.WRITE, p.REG_WRITE):
            return len(params) >= 3 and _covers_fields(_u16(params, 0), len(params) - 2)
        if inst == p.FACTORY_RESET:
            return len(params) == 1
        if inst in (p.SYNC_READ, p.FAST_SYNC_READ):
            return len(params) >= 5 and all(i <= p.MAX_ID for i in params[4:])
        if inst == p.SYNC_WRITE:
            if len(params) < 4:
                return False
            n = _u16(params, 2)
            body = len(params) - 4
            return (n > 0 and body > 0 and body % (n + 1) == 0
                    and _covers_fields(_u16(params, 0), n))
        if inst in (p.BULK_READ, p.FAST_BULK_READ):
            return bool(params) and len(params) % 5 == 0
        if inst == p.BULK_WRITE:
            return _bulk_write_entries(params) is not None
        return True


def _u16(b: bytes, k: int) -> int:
    return b[k] | (b[k + 1] << 8)


def _covers_fields(address: int, length: int) -> bool:
    items = ct.fields_in(address, length)
    return bool(items) and all(f.address >= address and f.end <= address + length
                               for f in items)


def _bulk_write_entries(params: bytes) -> list[tuple[int, int, bytes]] | None:
    out, k = [], 0
    while k < len(params):
        if k + 5 > len(params):
            return None
        dxl_id, addr, n = params[k], _u16(params, k + 1), _u16(params, k + 3)
        if n == 0 or k + 5 + n > len(params):
            return None
        out.append((dxl_id, addr, params[k + 5:k + 5 + n]))
        k += 5 + n
    return out if out else None
