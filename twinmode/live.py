"""Twin mode on the hardware: the mirrored simulation follows the live joint states and
predicts each taxel tick by tick, beside the real taxel stream, into a session file.

- ``active``: the Table I procedure runs on the hardware (as ``etroll hw run``) while mirroring.
- ``passive``: other software drives the robot; the twin only listens. It sends no write
  instruction at all: state reads only, and closing the port leaves the torque as it is.

The loop runs at ``rate_hz`` (default 45 Hz, the taxels' rate; ``etroll twin --rate-hz``): each
tick drains the taxel stream, mirrors the tick with the newest sample as its real reading, and
hands every sample drained to the session, so the session holds the whole stream whatever the
tick rate.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from real import control_table as ct
from real.bus import ServoBus
from real.hardware import HardwareConfig, HardwareGripper, check_setup, gripper_state
from twin.gripper import Finger, GripperState


class PassiveGripper:
    """The hand's state from the bus, read only (no write instruction, ever): the joints are
    read as :class:`real.hardware.HardwareGripper` reads them (:func:`real.hardware.gripper_state`),
    the torque is never enabled, no goal is written, and closing leaves the torque as it is."""

    def __init__(self, config: HardwareConfig) -> None:
        self.config = config
        self.bus = ServoBus.from_config(config.bus_config())
        self._t0: float | None = None
        self._pulling = Finger.RUBBER

    def start(self) -> PassiveGripper:
        self.bus.open()
        self.bus.check_models()
        check_setup(self.bus, self.config.ids)
        self.bus.probe_fast_sync_read(self.config.ids)
        self._t0 = time.monotonic()
        return self

    def close(self) -> dict[int, str]:
        return self.bus.close(torque_off=False)

    @property
    def time_s(self) -> float:
        return 0.0 if self._t0 is None else time.monotonic() - self._t0

    def state(self) -> GripperState:
        """The joints now: one state read (reads only), stamped when it was sent (as
        :meth:`real.hardware.HardwareGripper.state`)."""
        t = self.time_s
        return gripper_state(self.config, self.bus.read_states(self.config.ids), t)

    def pulling(self) -> Finger:
        """The finger in a position mode pulls (the other pushes in current mode); read from
        the servos' Operating Mode (reads only)."""
        c = self.config
        modes = {f: self.bus.read_raw(c.finger_id(f), "operating_mode") for f in Finger}
        if modes[Finger.SENSING] == ct.CURRENT_MODE and modes[Finger.RUBBER] != ct.CURRENT_MODE:
            self._pulling = Finger.RUBBER
        elif modes[Finger.RUBBER] == ct.CURRENT_MODE and modes[Finger.SENSING] != ct.CURRENT_MODE:
            self._pulling = Finger.SENSING
        return self._pulling


def run_twin(config: HardwareConfig, taxel_port: str, object_name: str, writer_factory:
             Callable, *, mode: str = "active", procedure=None, palm=None,
             duration_s: float | None = None, taxel_baud: int = 115200,
             on_tick: Callable[[int, dict], None] | None = None, sensor_unit=None,
             physics=None, rate_hz: float | None = None, x0_m: float | None = None,
             observe: bool = True, observer=None) -> tuple[object, BaseException | None]:
    """Mirror the hardware into a session. ``writer_factory(x0_m)`` returns a
    :class:`twinmode.session.SessionWriter`. ``rate_hz``: the loop's rate, Hz (active: the
    procedure is run at it; passive: the polling rate; default: the procedure's, or the taxel
    rate passively, both 45 Hz). ``sensor_unit``: (BarometerArray, Calibration) of the strip
    to predict with (default the project's unit); ``physics``: the mirror's
    :class:`twin.world.PhysicsParams` (e.g. a params file's calibrated friction); ``observe``:
    the observer pulls the twin's object towards the real one (twinmode.observer; ``observer``:
    its twinmode.observer.ObserverParams, such as the object's edge radius); ``x0_m``:
    the object's known placement along the strip, m (default: placed by the observer, or by
    twinmode.mirror.estimate_initial_x0 without it). A session
    whose twin object left the strip, or started far from the midpoint, ends
    ``diverged: ...`` (twinmode.observer.session_problems), not ``complete``. Returns (the
    closed session's path, the exception that
    stopped the run or None); the torque is off (active) or untouched (passive) by then."""
    from real.tactile import TaxelStreamReader
    from real.taxel_format import TaxelStreamError, TaxelStreamLost
    from twin.procedure import run_procedure
    from twin.taxels import StreamingSensor, unit
    from twinmode.mirror import Mirror, estimate_initial_x0, pulling_by_phase

    if mode not in ("active", "passive"):
        raise ValueError(f"mode must be active or passive, got {mode!r}")
    if rate_hz is not None and not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz)
                                    and rate_hz > 0):
        raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
    array, calibration = sensor_unit or unit()
    if mode == "active":
        if rate_hz is not None:  # the procedure at this sampling rate (phases unchanged)
            procedure = dataclasses.replace(procedure, rate_hz=float(rate_hz))
        rate = procedure.rate_hz
    else:
        rate = float(rate_hz or array.params.sample_rate_hz)
    # built before the first tick: its first use imports scipy (~0.5 s), which no tick can pay;
    # fresh either way, so a replay starts it in the same state
    sensor = StreamingSensor(object_name, array, calibration, None, with_drift=False,
                             rate_hz=rate)
    reader = TaxelStreamReader(taxel_port, taxel_baud, n_taxels=array.params.n_taxels)
    gripper = HardwareGripper(config) if mode == "active" else PassiveGripper(config)
    writer = mirror = None
    error: BaseException | None = None
    ended = "complete"
    stats = {"ticks": 0}
    health: dict[str, list] = {"t": [], "real": [], "force": [], "correction": []}
    stream: list = []  # taxel samples drained and not yet handed to the writer
    newest = [None]  # the newest sample received so far

    def take() -> list:
        try:
            fresh = reader.drain()
        except TaxelStreamLost as exc:  # what arrived before the loss is still recorded
            stream.extend(exc.pending)
            raise
        stream.extend(fresh)
        if fresh:
            newest[0] = fresh[-1]
        return fresh

    def hand_over() -> None:
        if writer is not None and stream:
            writer.add_stream(stream)
            stream.clear()

    try:
        reader.start()
        reader.wait_for_first(5.0)
        gripper.start()
        pulling = pulling_by_phase([p.name for p in procedure.phases]) \
            if mode == "active" else None

        def tick(k: int, state: GripperState, phase: int, pull: Finger) -> None:
            nonlocal mirror, writer
            t = time.perf_counter()
            fresh = bool(take())
            sample = newest[0]
            real = np.asarray(sample.pressures_pa) if sample is not None else \
                np.full(array.params.n_taxels, np.nan)
            if mirror is None:  # the first tick: the same start as a replay of this session
                x0 = x0_m if x0_m is not None else 0.0 if observe else estimate_initial_x0(
                    real, array, baselines_known=sensor_unit is not None)
                mirror = Mirror(object_name, state, x0_m=x0, sensor=sensor, params=physics,
                                events=gripper.drive_events if mode == "active" else None,
                                observe=observe, observer=observer)
                writer = writer_factory(x0)
            hand_over()
            predicted = mirror.step(state, pull, real, fresh=fresh or k == 0)
            row = mirror.correction.as_row()
            writer.add(state, phase, real, predicted, mirror.last_inputs,
                       time.perf_counter() - t, correction=row)
            for key, v in (("t", state.time_s), ("real", real),
                           ("force", mirror.last_inputs[4]), ("correction", row)):
                health[key].append(v)
            stats["ticks"] = k + 1
            if on_tick is not None:
                on_tick(k, {"real": real, "predicted": predicted, "phase": phase})

        if mode == "active":
            run_procedure(gripper, procedure,
                          palm, on_sample=lambda k, st, ph: tick(k, st, ph, pulling[ph]))
        else:
            dt = 1.0 / rate
            every = max(1, round(0.2 * rate))  # the servos' modes re-read every 0.2 s
            t0 = time.monotonic()
            k = 0
            pull = Finger.RUBBER
            while duration_s is None or k * dt < duration_s:
                pull = gripper.pulling() if k % every == 0 else pull
                tick(k, gripper.state(), 0, pull)
                k += 1
                remaining = t0 + k * dt - time.monotonic()
                if remaining > 0:
                    time.sleep(remaining)
    except KeyboardInterrupt as exc:
        ended, error = "interrupted", exc
    except BaseException as exc:
        ended, error = f"fault: {type(exc).__name__}: {exc}", exc
    finally:
        unconfirmed = gripper.close()
        if unconfirmed:
            ended += f" (torque-off unconfirmed on IDs {sorted(unconfirmed)})"
        reader.stop()
        try:  # what arrived since the last tick: the session holds every sample received
            take()
        except TaxelStreamError:
            pass
        hand_over()
        info = {"enabled": observe}
        if mirror is not None:
            if mirror.observer is not None:
                info["reacquired"] = mirror.observer.reacquired
            info["edge_radius_m"] = mirror.obj.edge_radius_m
            info["angle0_rad"] = mirror.angle0_rad
            info["mirror_image"] = mirror.mirror_image
            info["regrasps"] = np.asarray(mirror.regrasps, dtype=float)
            mirror.close()
        if ended == "complete" and health["t"]:
            from twinmode.observer import session_problems

            problems = session_problems(np.asarray(health["t"]), np.asarray(health["real"]),
                                        np.asarray(health["force"]), sensor.calibration,
                                        array.params.used_channels,
                                        np.asarray(health["correction"]) if observe else None,
                                        regrasps=mirror.regrasps if mirror is not None else ())
            if problems:
                ended = "diverged: " + "; ".join(problems)
        events = gripper.drive_events if mode == "active" else None
        path = writer.close(ended, reader.stats(), drive_events=events, observer=info) \
            if writer is not None else None
    return path, error


def running_error(real: np.ndarray, predicted: np.ndarray, calibration, used) -> float:
    """The live line's figure: median over the used channels of the RMSE between calibrated
    real and predicted traces so far, N (NaN samples skipped)."""
    r = calibration.apply(np.asarray(real))[:, used]
    p = calibration.apply(np.asarray(predicted))[:, used]
    ok = np.isfinite(r).all(axis=1)
    if not ok.any():
        return math.nan
    return float(np.median(np.sqrt(np.mean((r[ok] - p[ok]) ** 2, axis=0))))
