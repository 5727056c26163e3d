"""``etroll hw setup``: bring XM430-W350-Rs to the E-TRoll's configuration.

A servo leaves the factory with ID 1, 57600 baud and a 0.5 ms Return Delay Time (e-Manual,
XM430-W350-R control table). The E-TRoll needs, per servo (:func:`target_registers`):

* its role's ID (:class:`real.hardware.HardwareConfig`: 1 sensing finger, 2 rubber finger, 3 palm
  pinion), so three new servos are set up one at a time (they all answer as ID 1 until then);
* Return Delay Time 0 and 1 Mbaud (:data:`real.budget.DEFAULT_BAUD`): the 45 Hz tick's traffic
  fits in 7 % of the tick instead of 120 % (:mod:`real.budget`);
* Homing Offset 0 (the joint's zero is configuration too: ``JointCalibration.zero_rad``);
* Drive Mode 0: normal direction (the joint's sign is configuration, ``JointCalibration``, so a
  reversed servo is a sign, not a register) and a velocity-based profile (``Goal``'s Profile
  Velocity is a speed, not a time: Drive Mode bit 2 clear), torque not switched on by a goal;
* Operating Mode 3 (position): the mode the hand powers up in (the fingers switch to current mode
  and back during a roll, ``real.hardware.HardwareGripper``);
* Min/Max Position Limit around the joint's travel, :data:`LIMIT_MARGIN_RAD` beyond it: the
  fingers' 0-180 deg (``theta = pi/2 + q``), the palm's 50-150 mm through the pinion. They hold
  for the calibration given (the joint's zero and sign).

Every write is made with the torque off (EEPROM, addresses 0-63, refuses writes otherwise) and read
back; the Baud Rate comes last (afterwards the servo listens at the new rate) and is checked by a
ping and a read-back of every item at the new rate. :func:`plan` says what will change and
:func:`apply` does it; ``--dry-run`` prints the plan and writes nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from real import control_table as ct
from real.budget import DEFAULT_BAUD
from real.bus import ServoBus
from real.errors import DynamixelError, NoReplyError
from real.hardware import HALF_PI, HardwareConfig

#: How far beyond the joint's travel the position limits sit, rad (assumption: 5 deg, room for a
#: servo's overshoot under load without letting a wrong goal drive a finger into the palm).
LIMIT_MARGIN_RAD = math.radians(5.0)
#: Return Delay Time the E-TRoll's servos get (address 9, units of 2 us): none.
RETURN_DELAY_TIME = 0
#: Drive Mode (address 10): normal direction, velocity-based profile, torque not on by a goal.
DRIVE_MODE = 0
#: The rates a scan tries, in order: the factory's first, then the E-TRoll's, then the rest.
SCAN_RATES = (57600, DEFAULT_BAUD, 115200, 2_000_000, 3_000_000, 4_000_000, 4_500_000, 9600)
ROLES = ("sensing", "rubber", "palm")


class SetupError(DynamixelError):
    """A bus that cannot be set up as asked, said in one line (what was found, what to do)."""


@dataclass(frozen=True)
class Found:
    """A servo that answered: its ID, the rate it answered at (bit/s), model and firmware."""

    dxl_id: int
    baud: int
    model_number: int
    firmware: int


@dataclass(frozen=True)
class Step:
    """One register to change on one servo: ``item`` from ``old`` to ``new`` (raw units)."""

    role: str
    item: str
    old: int
    new: int

    def describe(self) -> str:
        f = ct.field(self.item)
        if self.item == "baud_rate":
            old, new = ct.BAUD_RATES.get(self.old, self.old), ct.BAUD_RATES[self.new]
            return f"{self.role}: Baud Rate ({f.address}) {old} -> {new} bit/s"
        label = self.item.replace("_", " ").title().replace("Id", "ID")
        extra = ""
        if self.item == "return_delay_time":
            extra = f" ({self.old * 2} -> {self.new * 2} us)"
        elif self.item.endswith("position_limit"):
            extra = (f" ({math.degrees(ct.position_to_rad(self.old)):.1f} -> "
                     f"{math.degrees(ct.position_to_rad(self.new)):.1f} deg)")
        return f"{self.role}: {label} ({f.address}) {self.old} -> {self.new}{extra}"


@dataclass(frozen=True)
class Plan:
    """What :func:`apply` will do to one servo: it is at ``found``; afterwards it answers as
    ``target_id`` at ``target_baud``."""

    role: str
    found: Found
    target_id: int
    target_baud: int
    steps: tuple[Step, ...]

    def lines(self) -> list[str]:
        head = (f"{self.role}: ID {self.found.dxl_id} at {self.found.baud} baud (firmware "
                f"{self.found.firmware}) -> ID {self.target_id} at {self.target_baud} baud")
        if not self.steps:
            return [f"{head}: already set up"]
        return [head, *(f"  {s.describe()}" for s in self.steps)]


def role_id(config: HardwareConfig, role: str) -> int:
    return {"sensing": config.sensing_id, "rubber": config.rubber_id,
            "palm": config.palm_id}[role]


def joint_limits_raw(config: HardwareConfig, role: str) -> tuple[int, int]:
    """Min and Max Position Limit (raw) of ``role``'s servo: its joint's travel in motor angle by
    ``config``'s calibration, :data:`LIMIT_MARGIN_RAD` beyond it, inside 0-4095."""
    if role == "palm":
        g = config.spec
        q = [config.pinion_from_width(w) for w in (g.palm_width_min_m, g.palm_width_max_m)]
        cal = config.palm
    else:
        q = [-HALF_PI, HALF_PI]  # theta from 0 to 180 deg: q = theta - pi/2
        cal = config.sensing if role == "sensing" else config.rubber
    motor = sorted(cal.zero_rad + cal.sign * x for x in q)
    lo = ct.rad_to_position(motor[0] - LIMIT_MARGIN_RAD)
    hi = ct.rad_to_position(motor[1] + LIMIT_MARGIN_RAD)
    if lo < 0 or hi > 4095:
        raise SetupError(f"{role}: the joint's travel ({math.degrees(motor[0]):.0f} to "
                         f"{math.degrees(motor[1]):.0f} deg of motor angle) does not fit "
                         "position mode's 0-360 deg; move the joint's zero (its calibration) "
                         "towards 180 deg")
    return int(lo), int(hi)


def target_registers(config: HardwareConfig, role: str) -> dict[str, int]:
    """The raw value of each register :func:`apply` sets on ``role``'s servo, in write order
    (the ID last but one, the Baud Rate last)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    rates = {b: k for k, b in ct.BAUD_RATES.items()}
    if config.baud not in rates:
        raise SetupError(f"--baud {config.baud} is not an XM430 rate; choose from "
                         f"{', '.join(map(str, ct.BAUD_RATES.values()))}")
    lo, hi = joint_limits_raw(config, role)
    return {"operating_mode": ct.POSITION_MODE, "drive_mode": DRIVE_MODE, "homing_offset": 0,
            "return_delay_time": RETURN_DELAY_TIME, "min_position_limit": lo,
            "max_position_limit": hi, "id": role_id(config, role),
            "baud_rate": rates[config.baud]}


def _open(config: HardwareConfig, baud: int, ids: Iterable[int]) -> ServoBus:
    cfg = config.bus_config()
    return ServoBus(cfg.port, baud, tuple(ids), latency_timer_ms=cfg.latency_timer_ms,
                    retries=cfg.retries)


def scan(config: HardwareConfig, rates: Iterable[int] = SCAN_RATES, *,
         stop_at_first: bool = False,
         on_rate: Callable[[int], None] | None = None) -> list[Found]:
    """Every servo on ``config.port``: a broadcast ping at each rate in ``rates`` (the SDK waits
    its whole window: ~1.4 s at 57600 baud, ~0.8 s at 1 Mbaud). ``stop_at_first``: stop at the
    first rate where any servo answers."""
    found: list[Found] = []
    for baud in rates:
        if on_rate is not None:
            on_rate(baud)
        bus = _open(config, baud, (1,))
        try:
            bus.open()
            infos = bus.scan()
        finally:
            bus.close(torque_off=False)  # a ping writes nothing: nothing to turn off
        found += [Found(i, baud, info.model_number, info.firmware_version)
                  for i, info in sorted(infos.items())]
        if found and stop_at_first:
            break
    return found


def assign_roles(config: HardwareConfig, found: list[Found],
                 role: str | None) -> list[tuple[str, Found]]:
    """Which servo takes which role. With ``role``: the one servo on the bus (three new servos
    all answer as ID 1, so they are set up one at a time). Without: every role's ID must answer
    already (servos that only need their baud, delay and limits)."""
    wrong = [f for f in found if f.model_number != ct.MODEL_NUMBER]
    if wrong:
        f = wrong[0]
        raise SetupError(f"ID {f.dxl_id} at {f.baud} baud is model {f.model_number}, not an "
                         f"XM430-W350-R ({ct.MODEL_NUMBER})")
    if role is not None:
        if len(found) != 1:
            seen = ", ".join(f"ID {f.dxl_id} at {f.baud}" for f in found)
            raise SetupError(f"--role {role} sets up one servo, but {len(found)} answer ({seen}); "
                             "connect only the servo to set up")
        return [(role, found[0])]
    by_id: dict[int, list[Found]] = {}
    for f in found:
        by_id.setdefault(f.dxl_id, []).append(f)
    roles = []
    for r in ROLES:
        matches = by_id.get(role_id(config, r), [])
        if len(matches) != 1:
            seen = ", ".join(f"ID {f.dxl_id} at {f.baud}" for f in found) or "none"
            raise SetupError(f"no single servo with the {r} ID {role_id(config, r)} (found: "
                             f"{seen}); connect one servo at a time and give --role "
                             "sensing, rubber or palm")
        roles.append((r, matches[0]))
    return roles


def plan(config: HardwareConfig, roles: list[tuple[str, Found]]) -> list[Plan]:
    """Read each servo's registers and list the writes that bring it to
    :func:`target_registers` (nothing is written)."""
    plans = []
    for role, f in roles:
        target = target_registers(config, role)
        with _open(config, f.baud, (f.dxl_id,)) as bus:
            now = {name: bus.read_raw(f.dxl_id, name) for name in target}
            torque = bus.read_raw(f.dxl_id, "torque_enable")
            bus.close(torque_off=False)  # nothing was written
        steps = [Step(role, "torque_enable", 1, 0)] if torque else []
        steps += [Step(role, name, now[name], raw) for name, raw in target.items()
                  if now[name] != raw]
        plans.append(Plan(role, f, target["id"], config.baud, tuple(steps)))
    return plans


def apply(config: HardwareConfig, plans: list[Plan],
          say: Callable[[str], None] = print) -> None:
    """Make each plan's writes, each read back, then check every register at the servo's new ID
    and rate. The torque stays off (it is turned off first when on)."""
    for pl in plans:
        f = pl.found
        if pl.steps:
            with _open(config, f.baud, (f.dxl_id,)) as bus:
                dxl_id = f.dxl_id
                for step in pl.steps:
                    try:
                        bus.write_raw(dxl_id, step.item, step.new)
                    except NoReplyError:
                        # the servo may answer as its new ID, or at its new rate, or not at all:
                        # the e-Manual does not say; the read-back below decides
                        if step.item not in ("id", "baud_rate"):
                            raise
                    if step.item == "baud_rate":
                        say(f"  {step.describe()}: written")
                        continue  # read back at the new rate, below
                    if step.item == "id":
                        dxl_id = step.new
                        try:
                            bus.ping(dxl_id)
                        except NoReplyError:
                            raise SetupError(f"{pl.role}: no answer as ID {dxl_id} after "
                                             f"writing it (ID {step.old} before)") from None
                    got = bus.read_raw(dxl_id, step.item)
                    if got != step.new:
                        raise SetupError(f"{pl.role}: {step.item} reads back {got}, not "
                                         f"{step.new}")
                    say(f"  {step.describe()}: written and read back")
                bus.close(torque_off=False)  # confirmed off above; the old ID/rate is gone
        verify(config, pl)
        say(f"{pl.role}: ID {pl.target_id} at {pl.target_baud} baud, checked")


def verify(config: HardwareConfig, pl: Plan) -> None:
    """The servo answers as ``pl.target_id`` at ``pl.target_baud`` with every target register
    and the torque off; :class:`SetupError` otherwise."""
    target = target_registers(config, pl.role)
    with _open(config, pl.target_baud, (pl.target_id,)) as bus:
        try:
            bus.ping(pl.target_id)
        except NoReplyError:
            raise SetupError(f"{pl.role}: no answer as ID {pl.target_id} at {pl.target_baud} "
                             "baud after the setup") from None
        for name, raw in target.items():
            got = bus.read_raw(pl.target_id, name)
            if got != raw:
                raise SetupError(f"{pl.role}: {name} is {got} after the setup, not {raw}")
