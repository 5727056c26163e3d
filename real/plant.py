"""The emulated E-TRoll: three XM430s on a pseudo-terminal and a taxel stream on another, with
the project's own simulation behind them as the plant, driven in real time by the commands the
servos receive.

The plant stands in for the real robot: its parameters (:class:`PlantParams`, a TOML file) differ
from the twin's defaults (friction, the strip's per-taxel gains and hole offset, noise, the
servos' command dead time), so that a twin with default parameters sees a gap to close.

Between runs: when every servo's torque goes off after a run (its end, a fault, Ctrl-C), the
operator takes the object out, sets the hand back and places the object again, held between
the open fingers until the next grasp closes on it; so one ``etroll emulate`` serves any number
of runs, each from the same start.

The plant's parameters and its file are :mod:`real.plant_params`.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from real import control_table as ct
from real import setup
from real.emulator import EmulatedBus, EmulatedServo, EmulatedTaxelPort, FaultSpec
from real.hardware import HALF_PI, HardwareConfig
from real.plant_params import PlantParams
from twin.gripper import Finger


class ServoSlop:
    """What a real finger servo adds to a position command that the twin's world does not
    model (engine-free): gear backlash, a dead band of ``backlash_rad`` that a reversing goal
    must cross before the output moves (the output's goal stays within half of it of the
    commanded one, where it was), and compliance, the output giving way under its load by
    torque / ``stiffness_nm_per_rad`` (0: stiff)."""

    def __init__(self, backlash_rad: float = 0.0, stiffness_nm_per_rad: float = 0.0) -> None:
        self.backlash_rad = float(backlash_rad)
        self.stiffness = float(stiffness_nm_per_rad)
        self._out: dict = {}

    @property
    def active(self) -> bool:
        return self.backlash_rad > 0 or self.stiffness > 0

    def target(self, finger: Finger, theta_rad: float, torque_nm: float) -> float:
        """The output's goal for a commanded ``theta_rad`` under ``torque_nm`` (theta sense)."""
        half = 0.5 * self.backlash_rad
        prev = self._out.get(finger, theta_rad)
        out = min(max(prev, theta_rad - half), theta_rad + half)
        self._out[finger] = out
        if self.stiffness > 0:
            out -= torque_nm / self.stiffness
        return out


class SlopGripper:
    """A :class:`twin.world.SimWorld` whose finger servos have a plant's backlash and
    compliance (:class:`ServoSlop`): position commands are passed on through the slop, and
    again at every ``advance`` with the load of that moment; everything else is the world's."""

    def __init__(self, world, slop: ServoSlop) -> None:
        self.world, self.slop = world, slop
        self._position: dict = {}  # finger: (commanded theta, profile velocity)

    def __getattr__(self, name: str):
        return getattr(self.world, name)

    def _send(self, finger: Finger) -> None:
        theta, speed = self._position[finger]
        torque = float(self.world.state().torque_nm[finger])
        self.world.command_finger_position(finger, self.slop.target(finger, theta, torque),
                                           speed)

    def command_finger_position(self, finger: Finger, theta_rad: float,
                                profile_velocity_rad_s: float) -> None:
        self._position[finger] = (theta_rad, profile_velocity_rad_s)
        self._send(finger)

    def command_finger_torque(self, finger: Finger, torque_nm: float) -> None:
        self._position.pop(finger, None)
        self.world.command_finger_torque(finger, torque_nm)

    def advance(self, until_s: float) -> None:
        for finger in list(self._position):
            self._send(finger)
        self.world.advance(until_s)


@dataclass(frozen=True)
class TaxelFaults:
    """Faults of the emulated taxel stream: ``garbage`` = probability per sample of a burst of
    random bytes (and a truncated line) instead of the sample."""

    garbage: float = 0.0


def parse_faults(text: str | None) -> tuple[FaultSpec, TaxelFaults]:
    """The ``--faults`` grammar: real.emulator.FaultSpec's items for the servo bus, plus
    ``taxel_garbage=P`` for the taxel stream; ``vanish@T`` takes both ports away at T s."""
    if not text:
        return FaultSpec(), TaxelFaults()
    servo_items, garbage = [], 0.0
    for item in (x.strip() for x in text.split(",")):
        if item.startswith("taxel_garbage="):
            try:
                garbage = float(item.split("=", 1)[1])
            except ValueError:
                raise ValueError(f"fault spec item {item!r}: P must be a number") from None
            if not 0.0 <= garbage <= 1.0:
                raise ValueError(f"fault spec item {item!r}: a probability must be in [0, 1]")
        elif item:
            servo_items.append(item)
    return FaultSpec.parse(",".join(servo_items)), TaxelFaults(garbage)


@dataclass
class PlantStats:
    """What the plant loop measured (real-time behaviour of the emulator)."""

    steps: int = 0
    late_steps: int = 0  # physics steps that started more than one step late
    taxel_samples: int = 0
    taxel_dropped: int = 0
    max_lag_s: float = 0.0
    runs: int = 0  # runs ended (every torque off after some was on): the object placed again
    errors: list[str] = field(default_factory=list)


class EmulatedETroll:
    """Three emulated XM430s and the emulated taxel stream, with a simulated plant behind them.

    ``start()`` opens both pseudo-terminals and returns (servo port, taxel port); the plant runs
    in a background thread in real time until ``stop()``. Everything is stopped by its handle.

    ``bus_process``: the servos answer from a process of their own
    (:class:`real.emulator.bus_process.BusProcess`, joined to the plant by shared memory), as a
    real servo answers from its own microcontroller whatever the plant's load; :attr:`bus` and
    :meth:`servo` are then not available (the servos' memory is in the other process) and
    :attr:`bus_report` says what the bus did once stopped. Otherwise the bus is a thread of this
    process (``switch_interval_s`` then shortens the interpreter's switch interval so that it
    gets the GIL from the plant's thread soon enough)."""

    def __init__(self, params: PlantParams | None = None, hardware: HardwareConfig | None = None,
                 faults: str | None = None, seed: int = 0, taxel_rate_hz: float | None = None,
                 switch_interval_s: float | None = 5e-5, bus_process: bool = False) -> None:
        self.params = params or PlantParams()
        self.hardware = hardware or HardwareConfig()
        self.servo_faults, self.taxel_faults = parse_faults(faults)
        self.rng = np.random.default_rng([seed, 99])
        self._seed = int(seed)
        self._switch = switch_interval_s
        self.stats = PlantStats()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.bus: EmulatedBus | None = None
        self.bus_process = bool(bus_process)
        self._bus_proc = None  # real.emulator.bus_process.BusProcess, in that mode
        self._link = None  # its PlantLink
        #: the bus process's report once stopped (bus_process mode)
        self.bus_report = None
        self.servo_port: str | None = None
        self.taxel_port: str | None = None
        self.taxels: EmulatedTaxelPort | None = None
        self.world = None
        self._taxel_rate = taxel_rate_hz
        self._grasp_began: float | None = None
        self.error: BaseException | None = None
        #: the plant's ground truth at each taxel sample, for checking a twin against it:
        #: (time s since the plant started, object link-frame position (3,) m, quaternion (4,))
        self.truth: list[tuple[float, np.ndarray, np.ndarray]] = []
        #: (taxel samples sent so far, the last one's device time in us, unwrapped), set after
        #: each sample's write in one assignment, so another thread reads a consistent pair (a
        #: benchmark counts what was sent within a window); a write the full pty buffer
        #: dropped counts as sent (the host did not read it in time)
        self.taxel_sent: tuple[int, int] = (0, -1)

    # --- lifetime -------------------------------------------------------------------------------
    def start(self) -> tuple[str, str]:
        from twin.taxels import StreamingSensor

        p, hw = self.params, self.hardware
        self.world = self._new_world()
        array, calibration = p.strip()
        self.strip_calibration = calibration
        self.sensor = StreamingSensor(p.prism(), array, calibration,
                                      np.random.default_rng([p.seed, 3]),
                                      rate_hz=self._taxel_rate)
        registers = []
        for role, dxl_id in zip(setup.ROLES, hw.ids, strict=True):
            # as etroll hw setup leaves them, at the plant's baud and Return Delay Time
            regs = dict(setup.target_registers(hw, role))
            regs["id"] = dxl_id
            regs["return_delay_time"] = p.return_delay_time
            registers.append(regs)
        self._joint = {dxl_id: j for j, dxl_id in enumerate(hw.ids)}
        if self.bus_process:
            from real.emulator.bus_process import BusProcess

            self._bus_proc = BusProcess(registers, faults=self.servo_faults, seed=self._seed)
            # the servos start where the simulated joints are, and power on there
            servo_port = self._bus_proc.start(self._present_rows(), time.monotonic())
            self._link = self._bus_proc.link
        else:
            servos = {}
            for regs in registers:
                servos[regs["id"]] = servo = EmulatedServo()
                for name, raw in regs.items():
                    servo.set_raw(name, raw)
            # the servo wired to each joint, by the ID it had at power-up: writing its ID
            # register renames it on the bus (as a real XM430 does, at once) but it drives the
            # same joint
            self._joint_servo = dict(servos)
            self.bus = EmulatedBus(servos, faults=self.servo_faults, rng=self.rng,
                                   default_plant=False, switch_interval_s=self._switch)
            self._publish()  # the servos report where the simulated joints are before any read
            for servo in servos.values():
                servo.power_on()  # Goal Position := Present Position, as a servo powering up
            servo_port = self.bus.start()
        try:
            self.taxels = EmulatedTaxelPort()
            self._thread = threading.Thread(target=self._run, name="etroll-plant", daemon=True)
            self._thread.start()
        except BaseException:
            self.stop()
            raise
        self.servo_port, self.taxel_port = servo_port, self.taxels.port
        return servo_port, self.taxels.port

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self.bus is not None:
            self.bus.stop()
        if self._bus_proc is not None:
            self.bus_report = self._bus_proc.stop()
            self._bus_proc = None
        if self.taxels is not None:
            self.taxels.close()
        if self.world is not None:
            self.world.close()
            self.world = None

    def __enter__(self) -> EmulatedETroll:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _new_world(self):
        """The plant at the start of a run: the hand open, the object where the plant file
        puts it, held by the operator between the open fingers until the grasp closes on it."""
        from twin.world import SimWorld

        p = self.params
        world = SimWorld(p.prism(), x0_m=p.x0_m, angle0_rad=p.angle0_rad, params=p.physics())
        world.hold_object()
        self.slop = ServoSlop(p.backlash_rad, p.servo_stiffness_nm_per_rad)
        self._grasp_began = None
        return world

    def host_config(self, **kw: Any) -> HardwareConfig:
        """The host's configuration for this emulator: its servo port and mapping, with the
        SDK's default 16 ms LATENCY_TIMER and two retries. An emulator sharing the host's
        machine (and, in process, its interpreter) answers late under load; the 1 ms window of
        a low-latency adapter then loses replies that a real bus would deliver."""
        hw = self.hardware
        base = {"port": self.servo_port or "", "baud": hw.baud,
                "sensing_id": hw.sensing_id, "rubber_id": hw.rubber_id, "palm_id": hw.palm_id,
                "sensing": hw.sensing, "rubber": hw.rubber, "palm": hw.palm,
                "palm_zero_width_m": hw.palm_zero_width_m, "latency_timer_ms": 16, "retries": 2}
        base.update(kw)
        return HardwareConfig(**base)

    def servo(self, finger_or_palm: Finger | str) -> EmulatedServo:
        hw = self.hardware
        dxl_id = hw.palm_id if finger_or_palm == "palm" else hw.finger_id(finger_or_palm)
        if self.bus_process:
            raise RuntimeError("the servos live in the bus process: no EmulatedServo here")
        if self.bus is None:
            raise RuntimeError("the emulator is not started")
        return self._joint_servo[dxl_id]

    def _goals(self) -> dict:
        """Each joint's servo goals, by the servo's power-up ID."""
        if self._link is not None:
            goals = self._link.goals()
            if any(g is None for g in goals):
                raise RuntimeError("the servo bus process stored no goals")
            return {dxl_id: goals[j] for dxl_id, j in self._joint.items()}
        return {i: self._joint_servo[i].goals() for i in self.hardware.ids}

    # --- the plant loop -------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # reported by the command; the thread must not vanish
            self.error = exc
            self.stats.errors.append(f"{type(exc).__name__}: {exc}")

    def _loop(self) -> None:
        assert self.world is not None and (self.bus is not None or self._bus_proc is not None)
        p = self.params
        dt = 1.0 / p.physics_hz
        taxel_dt = 1.0 / self.sensor.rate_hz
        queue: collections.deque = collections.deque()  # (apply_at_s, goals) for the dead time
        applied = None
        t0 = time.monotonic()
        next_taxel = 0.0
        vanish_at = self.servo_faults.vanish_at_s
        was_powered = False
        world_k0 = 0  # the plant step the present world started at
        k = 0
        while not self._stop.is_set():
            target = t0 + k * dt
            now = time.monotonic()
            if target > now:
                time.sleep(target - now)
            else:
                lag = now - target
                self.stats.max_lag_s = max(self.stats.max_lag_s, lag)
                if lag > dt:
                    self.stats.late_steps += 1
            sim_t = k * dt
            if self._bus_proc is not None and k % 60 == 0:  # 4 Hz
                why = self._bus_proc.error()
                if why is not None:
                    raise RuntimeError(f"servo bus: {why}")
            goals = self._goals()
            powered = any(g.torque_enabled for g in goals.values())
            if was_powered and not powered:
                # a run ended (every torque off): the operator takes the object out, sets the
                # hand back and places the object again for the next run (a new plant world at
                # the plant file's pose; the servos report its joints before any host reads)
                self.world.close()
                self.world = self._new_world()
                queue.clear()
                applied = None
                self.stats.runs += 1
                world_k0 = k
            was_powered = powered
            queue.append((sim_t + p.dead_time_s, goals))
            while queue and queue[0][0] <= sim_t + 1e-12:
                applied = queue.popleft()[1]
            if applied is not None:
                self._apply(applied)
                if self.world.object_held:
                    self._maybe_release(applied, sim_t)
            self.world.advance((k + 1 - world_k0) * dt)
            k += 1
            self.stats.steps = k
            self._publish()
            if vanish_at is not None and sim_t >= vanish_at:
                self.taxels.vanish()
                vanish_at = None
            if sim_t + 1e-12 >= next_taxel:
                self._taxel_sample(sim_t, next_taxel)
                next_taxel += taxel_dt

    def _apply(self, goals) -> None:
        """The servos' goals, applied to the simulated joints (XM430 semantics)."""
        w, hw = self.world, self.hardware
        st = w.state()
        for finger in Finger:
            g = goals[hw.finger_id(finger)]
            cal = hw.sensing if finger == Finger.SENSING else hw.rubber
            if not g.torque_enabled:
                # torque off: the 353.5:1 gearbox holds the joint (assumption)
                w.command_finger_position(finger, float(st.theta_rad[finger]),
                                          w.spec.servo.no_load_speed_rad_s)
            elif g.mode == ct.CURRENT_MODE:
                amps = cal.sign * ct.current_to_a(g.goal_current)
                w.command_finger_torque(finger, ct.current_to_torque_nm(amps))
            elif g.mode in (ct.POSITION_MODE, ct.EXTENDED_POSITION_MODE,
                            ct.CURRENT_BASED_POSITION_MODE):
                q = cal.sign * (ct.position_to_rad(g.goal_position) - cal.zero_rad)
                speed = ct.BY_NAME["profile_velocity"].to_si(g.profile_velocity)
                speed = speed if speed > 0 else w.spec.servo.no_load_speed_rad_s
                goal = HALF_PI + q
                if self.slop.active:
                    goal = self.slop.target(finger, goal, float(st.torque_nm[finger]))
                w.command_finger_position(finger, goal, speed)
        g = goals[hw.palm_id]
        if g.torque_enabled and g.mode in (ct.POSITION_MODE, ct.EXTENDED_POSITION_MODE,
                                           ct.CURRENT_BASED_POSITION_MODE):
            q = hw.palm.sign * (ct.position_to_rad(g.goal_position) - hw.palm.zero_rad)
            w.command_palm_width(hw.width_from_pinion(q))
        else:
            w.command_palm_width(st.palm_width_m)

    def _maybe_release(self, goals, sim_t: float) -> None:
        """The operator lets go once a finger in current mode presses on the object (its surface
        carries more than 0.05 N, a twentieth of the paper's ~1 N grip: assumption), or at the
        latest 0.5 s after the grasp began (a held object must not stay pinned in space)."""
        w, hw = self.world, self.hardware
        pushing = [f for f in Finger if goals[hw.finger_id(f)].torque_enabled
                   and goals[hw.finger_id(f)].mode == ct.CURRENT_MODE]
        if not pushing:
            return
        if self._grasp_began is None:
            self._grasp_began = sim_t
        if (sim_t - self._grasp_began >= 0.5
                or max(w.surface_contacts(f).total_n for f in pushing) > 0.05):
            w.release_object()

    def _present_rows(self) -> list[tuple[int, int, int]]:
        """Each joint's present state for its servo, in :attr:`hardware`'s ID order: (position,
        velocity, current) in control-table units of the motor's own frame."""
        w, hw = self.world, self.hardware
        st = w.state()
        rows = {}
        for finger in Finger:
            cal = hw.sensing if finger == Finger.SENSING else hw.rubber
            q = float(st.theta_rad[finger]) - HALF_PI
            amps = ct.torque_to_current_a(float(st.torque_nm[finger]))
            rows[hw.finger_id(finger)] = _raw(cal, q, float(st.theta_dot_rad_s[finger]), amps)
        q_palm = hw.pinion_from_width(st.palm_width_m)
        v_palm = st.palm_width_rate_m_s / (2.0 * hw.pinion_radius_m)
        rows[hw.palm_id] = _raw(hw.palm, q_palm, v_palm, 0.0)
        return [rows[i] for i in hw.ids]

    def _publish(self) -> None:
        """The simulated joints' state into the servos' Present registers."""
        rows = self._present_rows()
        if self._link is not None:
            try:
                self._link.publish(time.monotonic(), rows)
            except OSError as e:
                raise RuntimeError(f"servo bus: {self._bus_proc.error() or e}") from None
        else:
            for dxl_id, row in zip(self.hardware.ids, rows, strict=True):
                self._joint_servo[dxl_id].set_present(*row)

    def _taxel_sample(self, sim_t: float, device_s: float) -> None:
        """The strip's sample due at ``device_s`` on the device's own clock (one a sampling
        period; it was stamped with the physics step's time, so the period read 20,833 or
        25,000 us and the host logged 48 Hz for 45), sensed from the plant at ``sim_t``, the
        first physics step at or after it (at most one step, 4.2 ms at 240 Hz, later)."""
        w = self.world
        st = w.state()
        pos, quat = w.object_pose()
        self.truth.append((sim_t, np.asarray(pos, dtype=float), np.asarray(quat, dtype=float)))
        force = w.surface_contacts(Finger.SENSING).total_n
        raw = self.sensor.step(float(st.theta_rad[Finger.SENSING]), st.palm_width_m, pos, quat,
                               force)
        if self.taxel_faults.garbage and self.rng.random() < self.taxel_faults.garbage:
            self.taxels.write_garbage(self.rng, int(self.rng.integers(1, 40)))
        device_us = int(round(device_s * 1e6))
        if not self.taxels.write_sample(device_us, raw):
            self.stats.taxel_dropped += 1
        self.stats.taxel_samples += 1
        self.taxel_sent = (self.stats.taxel_samples, device_us)


def _raw(cal, q: float, v: float, amps: float) -> tuple[int, int, int]:
    """A joint's angle ``q`` (rad), speed ``v`` (rad/s) and current (A) as its servo's Present
    Position, Velocity and Current (units, motor frame) through the host's calibration ``cal``
    (zero and sign), the current within the register's range."""
    pos = ct.BY_NAME["present_position"]
    vel = ct.BY_NAME["present_velocity"]
    cur = ct.BY_NAME["present_current"]
    lo, hi = cur.raw_range
    return (int(round((cal.zero_rad + cal.sign * q) / pos.scale)),
            int(round(cal.sign * v / vel.scale)),
            int(min(max(round(cal.sign * amps / cur.scale), lo), hi)))


def lockstep_run(params: PlantParams, procedure=None, *, seed: int = 0, index: int = 0,
                 x0_m: float | None = None, angle0_rad: float | None = None) -> dict:
    """One run of the emulated robot stepped in lockstep with its host: the plant's physics
    (its own friction) runs the procedure through the same controllers, and each 45 Hz sample
    is what ``etroll hw run`` would record (the joints at the XM430's resolution: 4096 steps a
    turn, 2.69 mA of current; the palm through its pinion), with the plant's own strip sensing
    it (its gains, hole offset, noise). Deterministic, and free of the real-time emulator's
    timing, so a test or a benchmark can replay it in the twin and score the twin's object
    against ``truth`` (the plant's own object at every sample).

    The placement: ``x0_m`` and ``angle0_rad`` (default: the paper's rule, drawn from ``seed``
    and ``index`` as a roll's, within 10 mm of the midpoint at a random angle).

    Returns a record in the shape of :func:`twin.io.read_roll_file` (for
    :func:`twinmode.mirror.replay`) with ``truth`` = {"t", "object_pos" (T, 3), "object_quat"
    (T, 4)} added."""
    import json

    from twin.procedure import TABLE_I
    from twin.roll import RollConfig, initial_pose, run_roll
    from twin.taxels import across_extent, roll_line_loads, sense

    procedure = procedure or TABLE_I
    p = params
    if x0_m is None or angle0_rad is None:
        d_x0, d_angle = initial_pose(p.object, seed, index)
        x0_m = d_x0 if x0_m is None else x0_m
        angle0_rad = d_angle if angle0_rad is None else angle0_rad
    prism = p.prism()
    cfg = RollConfig(object_name=p.object, x0_m=float(x0_m), angle0_rad=float(angle0_rad),
                     seed=seed, index=index, physics=p.physics(),
                     custom_object=None if prism.name == p.object else prism)
    slop = ServoSlop(p.backlash_rad, p.servo_stiffness_nm_per_rad)
    roll = run_roll(cfg, procedure,
                    drive=(lambda world: SlopGripper(world, slop)) if slop.active else None)
    array, calibration = p.strip()
    # the plant's strip, as its taxel stream senses (drift and noise from the plant's seed)
    grid, q = roll_line_loads(roll, array.params)
    ext = np.array([across_extent(float(y), cfg.prism.height_m, array.params.strip_width_m)
                    for y in roll.object_pos_m[:, 1]])
    raw = sense(q, grid, ext, array, calibration, np.random.default_rng([p.seed, 3, seed, index]),
                roll.rate_hz).raw_pa
    pos_step = ct.BY_NAME["present_position"].scale  # rad a step
    cur = ct.BY_NAME["present_current"]

    def encoder(rad: np.ndarray) -> np.ndarray:
        return np.round(rad / pos_step) * pos_step

    def current(torque: np.ndarray) -> np.ndarray:
        amps = np.vectorize(ct.torque_to_current_a)(torque)
        steps = np.clip(np.round(amps / cur.scale), *cur.raw_range)
        return np.vectorize(ct.current_to_torque_nm)(steps * cur.scale)

    hw = HardwareConfig()
    pinion = np.array([hw.pinion_from_width(float(w)) for w in roll.palm_width_m])
    width = np.array([hw.width_from_pinion(float(q)) for q in encoder(pinion)])
    return {
        "config": {"object_name": p.object, "x0_m": float(x0_m),
                   "angle0_rad": float(angle0_rad), "seed": seed, "index": index},
        "phase_names": json.dumps(list(roll.phase_names)), "phase": roll.phase,
        "t": roll.t_s, "theta": HALF_PI + encoder(roll.theta_rad - HALF_PI),
        "theta_dot": roll.theta_dot_rad_s, "torque": current(roll.torque_nm),
        "palm_width": width, "palm_width_rate": roll.palm_width_rate_m_s,
        "taxels": {"raw": raw}, "rate_hz": roll.rate_hz,
        "truth": {"t": roll.t_s, "object_pos": roll.object_pos_m,
                  "object_quat": roll.object_quat_xyzw},
    }
