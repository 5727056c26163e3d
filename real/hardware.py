"""The E-TRoll hardware as a :class:`twin.gripper.Gripper`: three XM430-W350-R servos on one
Dynamixel bus (dynamixel-sdk, Protocol 2.0, through :class:`real.bus.ServoBus`).

The same :func:`twin.procedure.run_procedure` and palm controllers that drive the simulation
drive it, unchanged. Joint conventions (configuration, :class:`HardwareConfig`):

- a finger's angle to the palm ``theta = pi/2 + q``, with ``q`` the servo's joint angle
  (``q = sign * (motor - zero)``, :class:`real.bus.JointCalibration`): ``zero`` is the motor
  angle at which the finger stands perpendicular;
- the palm width ``w = palm_zero_width + 2 r q_palm``: one pinion of pitch radius ``r`` drives
  both racks (paper Fig. 3), so the width changes by twice the rack travel ``r q``.

Safety: :meth:`HardwareGripper.close` (and leaving the ``with`` block, however it is left) turns
the torque off on every servo before it closes the port; a palm width outside the paper's
50-150 mm is refused before any command is sent.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from real import control_table as ct
from real.budget import DEFAULT_BAUD
from real.bus import Goal, JointCalibration, ServoBus, ServoBusConfig, ServoState
from real.errors import NotSetUpError
from twin.gripper import DriveEvent, Finger, GripperState
from urdf.spec import DEFAULT_GRIPPER, GripperSpec

HALF_PI = math.pi / 2


@dataclass(frozen=True)
class HardwareConfig:
    """How the hand's servos map to its joints. Every field is configuration (a TOML table
    ``[hardware]``), not a constant: ports, IDs, direction signs and zero offsets differ from one
    E-TRoll to the next.

    Defaults: IDs 1 (sensing finger), 2 (rubber finger), 3 (palm pinion), 1 Mbaud
    (:data:`real.bus.DEFAULT_BAUD`: what ``etroll hw setup`` sets; the XM430's factory 57600 is
    too slow for the 45 Hz tick), every zero at motor angle pi (raw 2048, the middle of position
    mode's 0-4095 range) so that +-90 deg of finger travel and the palm's +-2.1 rad of pinion
    travel both stay inside position mode. ``palm_zero_width_m``: the palm width at that zero,
    100 mm (assumption: set it by measuring the width at the zero; ``etroll hw ping`` prints the
    width it computes). ``pinion_radius_m``: urdf.spec (assumption: module 1, 24 teeth)."""

    port: str = ""
    baud: int = DEFAULT_BAUD
    sensing_id: int = 1
    rubber_id: int = 2
    palm_id: int = 3
    sensing: JointCalibration = field(default_factory=lambda: JointCalibration(1, math.pi))
    rubber: JointCalibration = field(default_factory=lambda: JointCalibration(1, math.pi))
    palm: JointCalibration = field(default_factory=lambda: JointCalibration(1, math.pi))
    palm_zero_width_m: float = 0.100
    pinion_radius_m: float = DEFAULT_GRIPPER.pinion_radius_m
    # The fingers' current limit in current mode, A: twice the Table I push torque's current is
    # ample; the XM430's own Current Limit (EEPROM) stays at its factory 3.2 A.
    max_push_current_a: float = 1.0
    latency_timer_ms: int = 1
    retries: int = 2  # a read that gets no or a corrupt reply is tried twice more
    # the tick's packets (real.budget): Fast Sync Read when the servos answer it, one Bulk Write
    fast_sync_read: bool = True
    bulk_write: bool = True
    spec: GripperSpec = DEFAULT_GRIPPER

    def __post_init__(self) -> None:
        ids = (self.sensing_id, self.rubber_id, self.palm_id)
        if len(set(ids)) != 3:
            raise ValueError(f"servo IDs must differ, got {ids}")
        if not (self.pinion_radius_m > 0 and math.isfinite(self.pinion_radius_m)):
            raise ValueError(f"pinion_radius_m must be > 0, got {self.pinion_radius_m!r}")
        g = self.spec
        if not g.palm_width_min_m <= self.palm_zero_width_m <= g.palm_width_max_m:
            raise ValueError(f"palm_zero_width_m {self.palm_zero_width_m * 1e3:.1f} mm outside "
                             f"{g.palm_width_min_m * 1e3:.0f}-{g.palm_width_max_m * 1e3:.0f} mm")
        if not 0 < self.max_push_current_a <= 3.2:
            raise ValueError("max_push_current_a must be in (0, 3.2] A")

    @property
    def ids(self) -> tuple[int, int, int]:
        return (self.sensing_id, self.rubber_id, self.palm_id)

    def finger_id(self, finger: Finger) -> int:
        return self.sensing_id if finger == Finger.SENSING else self.rubber_id

    def bus_config(self) -> ServoBusConfig:
        return ServoBusConfig(port=self.port, baud=self.baud, ids=self.ids,
                              calibration={self.sensing_id: self.sensing,
                                           self.rubber_id: self.rubber,
                                           self.palm_id: self.palm},
                              latency_timer_ms=self.latency_timer_ms, retries=self.retries,
                              fast_sync_read=self.fast_sync_read, bulk_write=self.bulk_write)

    # joint conventions, shared with the emulated plant (real.plant) ---------------------------
    def width_from_pinion(self, q_rad: float) -> float:
        return self.palm_zero_width_m + 2.0 * self.pinion_radius_m * q_rad

    def pinion_from_width(self, width_m: float) -> float:
        return (width_m - self.palm_zero_width_m) / (2.0 * self.pinion_radius_m)

    def check_width(self, width_m: float) -> None:
        g = self.spec
        if not (math.isfinite(width_m) and
                g.palm_width_min_m - 1e-9 <= width_m <= g.palm_width_max_m + 1e-9):
            raise ValueError(f"palm width {width_m * 1e3:.1f} mm outside the paper's "
                             f"{g.palm_width_min_m * 1e3:.0f}-{g.palm_width_max_m * 1e3:.0f} mm")


def gripper_state(config: HardwareConfig, servos: Mapping[int, ServoState],
                  time_s: float) -> GripperState:
    """The hand's state from its servos' states (:meth:`real.bus.ServoBus.read_states` of
    ``config.ids``), by ``config``'s joint conventions; ``time_s``: the run's clock, s. The one
    reading of the joints, whether the hand is driven (:class:`HardwareGripper`) or only
    listened to (twin mode's passive gripper)."""
    fs, fr, palm = servos[config.sensing_id], servos[config.rubber_id], servos[config.palm_id]
    return GripperState(
        time_s=time_s,
        theta_rad=np.array((HALF_PI + fs.position_rad, HALF_PI + fr.position_rad)),
        theta_dot_rad_s=np.array((fs.velocity_rad_s, fr.velocity_rad_s)),
        torque_nm=np.array((fs.torque_nm, fr.torque_nm)),
        palm_width_m=config.width_from_pinion(palm.position_rad),
        palm_width_rate_m_s=2.0 * config.pinion_radius_m * palm.velocity_rad_s,
    )


def check_setup(bus: ServoBus, ids: tuple[int, ...]) -> None:
    """Refuse servos whose registers change what the host reads or means
    (:class:`real.errors.NotSetUpError`): Drive Mode's reverse bit (the joint's direction is
    configuration here, ``JointCalibration.sign``) or time-based profile bit (Profile Velocity
    would be a time), or a Homing Offset (the zero is ``JointCalibration.zero_rad``). Reads
    only."""
    for dxl_id in ids:
        mode = bus.read_raw(dxl_id, "drive_mode")
        if mode & 1:
            raise NotSetUpError(dxl_id, "Drive Mode", mode, "bit 0, reverse, is set: the joint's "
                                "direction is its calibration's sign here")
        if mode & 4:
            raise NotSetUpError(dxl_id, "Drive Mode", mode, "bit 2, a time-based profile, is "
                                "set: Profile Velocity would be read as a time")
        offset = bus.read_raw(dxl_id, "homing_offset")
        if offset:
            raise NotSetUpError(dxl_id, "Homing Offset", offset, "the joint's zero is its "
                                "calibration's zero here")


@dataclass
class TickTiming:
    """What :meth:`HardwareGripper.advance` measured: per tick the bus time (goal write plus
    the next state read, s) and how late the tick's deadline was met (s, 0 when on time)."""

    bus_s: list[float] = field(default_factory=list)
    lateness_s: list[float] = field(default_factory=list)

    def missed(self, period_s: float) -> int:
        """Deadlines missed by a whole period or more (a 45 Hz sample lost)."""
        return int(sum(1 for x in self.lateness_s if x >= period_s))


class HardwareGripper:
    """The hand on the bus, implementing :class:`twin.gripper.Gripper`.

    Position mode with Profile Velocity for the pulling finger, current mode for the pushing
    finger, position mode for the palm pinion. Commands are collected and sent by
    :meth:`advance` as one Bulk Write (:meth:`real.bus.ServoBus.write_goals`); :meth:`state` is
    one Fast Sync Read (a Sync Read when the servos do not answer it).
    :meth:`advance` sleeps on the monotonic clock (no busy loop) and records late ticks.

    Use as a context manager, or call :meth:`start` and :meth:`close` (always)."""

    def __init__(self, config: HardwareConfig, bus: ServoBus | None = None) -> None:
        if not config.port and bus is None:
            raise ValueError("HardwareConfig.port is empty: name the servo port")
        self.config = config
        self.bus = bus if bus is not None else ServoBus.from_config(config.bus_config())
        self._modes: dict[int, int] = {}
        self._pending: dict[int, Goal] = {}
        self._t0: float | None = None
        self.timing = TickTiming()
        self._last_read_s = 0.0
        #: every change of a finger's drive, in order (twin.gripper.DriveEvent): what held
        #: each joint between two state reads, for a mirror of this run
        self.drive_events: list[DriveEvent] = []

    # --- lifetime -------------------------------------------------------------------------------
    def start(self) -> HardwareGripper:
        """Open the bus, check that three XM430-W350-R answer, put all three in position mode
        holding where they stand, torque on; the clock starts."""
        c = self.config
        self.bus.open()
        try:
            self.bus.check_models()
            check_setup(self.bus, c.ids)
            self.bus.probe_fast_sync_read(c.ids)
            self.bus.load_limits()
            for dxl_id in c.ids:
                self.bus.set_operating_mode(dxl_id, ct.POSITION_MODE, enable_torque=False)
                self._modes[dxl_id] = ct.POSITION_MODE
                # hold where it stands when the torque comes on (Goal Position keeps whatever
                # it held before: a servo would jump to it at full speed)
                self.bus.write_raw(dxl_id, "goal_position",
                                   self.bus.read_raw(dxl_id, "present_position"))
            self.bus.set_torque(c.ids, True)
        except BaseException:
            self.close()
            raise
        self._t0 = time.monotonic()
        self.drive_events = [DriveEvent(0.0, f, "position") for f in Finger]
        return self

    def close(self) -> dict[int, str]:
        """Torque off on every servo, then close the port (never raises for a silent servo;
        returns the IDs whose torque-off could not be confirmed)."""
        return self.bus.close()

    def __enter__(self) -> HardwareGripper:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- Gripper interface ----------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return 0.0 if self._t0 is None else time.monotonic() - self._t0

    def state(self) -> GripperState:
        """The joints now: one state read (its time is added to the tick's bus time). The
        state's time is when the Sync Read was sent, the tick's first bus action: a fixed
        point of the tick, whatever the read then takes (its length varies with the bus, the
        retries and the adapter's latency; the servos sample their present values when the
        instruction reaches them, a constant wire time later)."""
        t = time.monotonic()
        servos = self.bus.read_states(self.config.ids)
        self._last_read_s = time.monotonic() - t
        return gripper_state(self.config, servos, 0.0 if self._t0 is None else t - self._t0)

    def command_finger_position(self, finger: Finger, theta_rad: float,
                                profile_velocity_rad_s: float) -> None:
        if not (math.isfinite(theta_rad) and 0.0 < theta_rad < math.pi):
            raise ValueError(f"finger angle {theta_rad!r} rad outside (0, pi)")
        dxl_id = self.config.finger_id(finger)
        speed = min(abs(profile_velocity_rad_s), self.config.spec.servo.no_load_speed_rad_s)
        goal = Goal(position_rad=theta_rad - HALF_PI, profile_velocity_rad_s=speed)
        if not self._switch_mode(dxl_id, ct.POSITION_MODE, goal):
            self._merge(dxl_id, goal)

    def command_finger_torque(self, finger: Finger, torque_nm: float) -> None:
        if not math.isfinite(torque_nm):
            raise ValueError(f"finger torque must be finite, got {torque_nm!r}")
        dxl_id = self.config.finger_id(finger)
        amps = ct.torque_to_current_a(torque_nm)
        limit = self.config.max_push_current_a
        goal = Goal(current_a=max(-limit, min(limit, amps)))
        if not self._switch_mode(dxl_id, ct.CURRENT_MODE, goal):
            self._merge(dxl_id, goal)

    def command_palm_width(self, width_m: float) -> None:
        c = self.config
        g = c.spec
        # the palm controllers clamp to the range like the simulated palm does; only a width
        # far outside (a bad command, not a controller's clamp) is refused
        if not math.isfinite(width_m):
            raise ValueError(f"palm width must be finite, got {width_m!r}")
        width = min(max(width_m, g.palm_width_min_m), g.palm_width_max_m)
        c.check_width(width)
        rack_speed = g.palm_speed_limit_m_s  # each rack, m/s (pinion at no-load speed)
        self._merge(c.palm_id, Goal(position_rad=c.pinion_from_width(width),
                                    profile_velocity_rad_s=rack_speed / c.pinion_radius_m))

    def advance(self, until_s: float) -> None:
        """Send the collected goals (one Bulk Write), then sleep until ``until_s`` on
        the monotonic clock since :meth:`start`."""
        if self._t0 is None:
            raise RuntimeError("HardwareGripper.start() first")
        t = time.monotonic()
        if self._pending:
            goals, self._pending = self._pending, {}
            self.bus.write_goals(goals)
        self.timing.bus_s.append(time.monotonic() - t + self._last_read_s)
        self._last_read_s = 0.0
        remaining = self._t0 + until_s - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
            self.timing.lateness_s.append(0.0)
        else:
            self.timing.lateness_s.append(-remaining)

    # --- helpers --------------------------------------------------------------------------------
    def _switch_mode(self, dxl_id: int, mode: int, goal: Goal) -> bool:
        """Change a servo's operating mode with its new goal in place before the torque comes
        back: a mode change resets Goal Current to the Current Limit (3.2 A, datasheet), which
        in current mode would clamp the object with the stall torque until the next tick.
        Returns False when the servo is already in ``mode`` (nothing done)."""
        if self._modes.get(dxl_id) == mode:
            return False
        self._pending.pop(dxl_id, None)  # goals of the old mode no longer apply
        finger = self._finger_of.get(dxl_id)
        if finger is not None:
            self.drive_events.append(DriveEvent(self.time_s, finger, "off"))
        self.bus.set_operating_mode(dxl_id, mode, enable_torque=False)
        self.bus.write_goals({dxl_id: goal})
        self.bus.set_torque(dxl_id, True)
        self._modes[dxl_id] = mode
        if finger is not None:
            current = mode == ct.CURRENT_MODE
            torque = ct.current_to_torque_nm(goal.current_a) if current and \
                goal.current_a is not None else math.nan
            self.drive_events.append(DriveEvent(self.time_s, finger,
                                                "current" if current else "position", torque))
        return True

    @property
    def _finger_of(self) -> dict[int, Finger]:
        return {self.config.finger_id(f): f for f in Finger}

    def _merge(self, dxl_id: int, goal: Goal) -> None:
        old = self._pending.get(dxl_id)
        if old is not None:
            goal = Goal(position_rad=goal.position_rad if goal.position_rad is not None
                        else old.position_rad,
                        current_a=goal.current_a if goal.current_a is not None else old.current_a,
                        profile_velocity_rad_s=goal.profile_velocity_rad_s
                        if goal.profile_velocity_rad_s is not None
                        else old.profile_velocity_rad_s)
        self._pending[dxl_id] = goal
