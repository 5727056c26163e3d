"""Twin mode's simulation: a world that follows measured joint states instead of running its
own procedure, and predicts, causally, what each taxel should read.

Choice of drive (docs/architecture.md, "Twin mode"): driving both fingers to their measured
angles over-constrains a rigid object (one encoder tick at the contact is ~0.13 mm, as large as
the solver's penetrations), so the grip force would come from solver error. The mirror drives
the pulling finger and the palm to their measured states (interpolated between samples at the
physics rate, with velocity feed-forward) and the pushing finger with its measured torque (from
its present current), as the real servo does in current mode; the object is simulated.

Which finger is driven how comes from the hardware's own log of its drives
(:class:`twin.gripper.DriveEvent`: each torque-off and torque-on of a mode switch) when there is
one: a finger in position mode tracks its measured angle, one in current mode holds the measured
torque (the goal torque while the measurement predates the switch), and one with its torque off
(the tens of milliseconds of a mode switch) is held by its gearbox, as the plant assumes. Without
a log (old recordings, passive listening) the phase's pulling finger is position-driven and the
other current-driven.

Causality: the prediction for tick k uses only the states up to tick k. At tick k the mirror
steps from t(k-1) to t(k), its targets moving linearly from state k-1 to state k, then senses.
"""

from __future__ import annotations

import math

import numpy as np

from twin.gripper import DriveEvent, Finger, GripperState
from twin.taxels import StreamingSensor
from twin.world import PhysicsParams, SimWorld
from twinmode.observer import OBSERVER_FIELDS, Correction, ObjectObserver, ObserverParams
from urdf.spec import DEFAULT_GRIPPER, PrismSpec, resolve_object, rounded_prism


def estimate_initial_x0(first_raw_pa: np.ndarray | None, array,
                        baselines_known: bool = False) -> float:
    """The object's initial position along the strip from its midpoint, m: eq. (4) with the
    fingers perpendicular puts the contact at l_mid (x0 = 0, Table I step 1). When the strip's
    own baselines are known (``baselines_known``: a params file fitted them) and the first tick
    already shows a clear contact (a taxel more than 50 Pa above its baseline: ten times the
    noise, assumption), the centre of that taxel instead. With the project's unit's baselines
    the test means nothing: a real barometer's baseline is its absolute pressure, off the
    unit's by hundreds of pascals (per chip, and with the weather), so a strip at rest would
    pass for a contact (measured: an emulated session started 26 mm off this way)."""
    if first_raw_pa is None or not baselines_known:
        return 0.0
    excess = np.asarray(first_raw_pa, dtype=float) - array.baselines_pa
    if not np.isfinite(excess).any() or np.nanmax(excess) < 50.0:
        return 0.0
    return float(array.centers_m[int(np.nanargmax(excess))])


def initial_angle_from_width(obj: PrismSpec | str, first: GripperState,
                             params: PhysicsParams | None = None) -> float | None:
    """The prism's angle about its axis (rad, in [0, half its symmetry]) whose extent across
    the fingers fills the first measured state's palm: Table I step 1 starts with both fingers
    perpendicular and the object between them at a random angle (paper III-C), the palm closed
    on it to within ``PhysicsParams.contact_gap_m`` each side (the world's own start). A prism
    across its corners is wider than across its faces (a 30 mm square at 35 deg: 41.7 mm), so
    the width says the angle, up to its mirror image (the observer's taxels tell those apart).
    None: a cylinder, fingers not perpendicular (a session joined mid-roll), or a width
    outside the prism's range by more than 1 mm (the hand was not closed on it). A rounded
    prism (urdf.spec.rounded_prism) gives its own, rounded extent."""
    o = resolve_object(obj)
    th = np.asarray(first.theta_rad, dtype=float)
    if o.is_cylinder or not np.all(np.abs(th - math.pi / 2) < math.radians(2.0)):
        return None
    p = params or PhysicsParams()
    extent = float(first.palm_width_m) - 2 * DEFAULT_GRIPPER.surface_offset_m \
        - 2 * p.contact_gap_m
    half = o.symmetry_rad / 2
    angles = np.linspace(0.0, half, 721)
    v = o.polygon_xz()
    x = np.cos(angles)[:, None] * v[None, :, 0] + np.sin(angles)[:, None] * v[None, :, 1]
    widths = x.max(axis=1) - x.min(axis=1)
    if not widths.min() - 1e-3 <= extent <= widths.max() + 1e-3:
        return None
    return float(angles[int(np.argmin(np.abs(widths - extent)))])


class Mirror:
    """A simulated E-TRoll that mirrors measured joint states, with the object simulated.

    ``first``: the first measured state (the world starts from it: palm width and finger
    angles); ``x0_m``/``angle0_rad``: the object's initial pose (see
    :func:`estimate_initial_x0`; ``angle0_rad`` None with the observer on: the angle the first
    width says, :func:`initial_angle_from_width`). ``sensor``: the taxel model whose readings
    are predicted. ``palm_width_m``: the world's starting palm width (default: the first
    state's when the angle came from it, else closed on the object).

    A prism held on its corners has a mirror image of the same width, which the strip tells
    apart only by the shape of a corner's pressure: that twin is mirrored beside this one from
    the first tick, and the one whose predicted taxels fit the real ones better is kept
    (``mirror_chosen``; ``MIRROR_RATIO``, ``MIRROR_DECIDE_S``)."""

    #: A twin finger this far from its measured angle, rad, while the observer is on, means the
    #: twin's object has left the grasp that still holds the real one: the real finger is
    #: stopped by its object, the twin's swings free. Against that, the widest a prism mis-turned
    #: in the grasp is moves a finger: a square turned 45 deg is 12.4 mm wider, 8 deg at the
    #: 85 mm contact. Measured (benchmarks/twin_accuracy.py's sessions): under 0.4 deg on the
    #: default plant's, up to 3.8 deg while the soft plant's square was mis-turned, and 100 deg
    #: once the twin's square had dropped out of the hand.
    LOST_GRASP_RAD = math.radians(15.0)
    #: The twin's object's pose in the sensing finger's frame is kept while both twin fingers
    #: are within this of the measured ones (rad) ...
    HELD_RAD = math.radians(5.0)
    #: ... and, the grasp lost, the object is put back as it was this long before (s: a dropping
    #: square swings the finger past LOST_GRASP_RAD within ~0.05 s of leaving its pose), the
    #: fingers on their measured angles
    REGRASP_BACK_S = 0.1
    #: how much of that pose history is kept, s
    HELD_HISTORY_S = 1.0

    #: The rubber's contact compliance for the "compliant" drive, N/m and N s/m: E A / t with
    #: E = 1 MPa (the sensor model's foundation), a 50 x 2 mm line patch over t = 3 mm:
    #: ~3e4 N/m (assumption, as docs/sources.md); damping chosen near critical for a 17 g object.
    COMPLIANT_STIFFNESS_N_M = 3.0e4
    COMPLIANT_DAMPING_N_S_M = 30.0
    DRIVES = ("current", "compliant")

    def __init__(self, obj: PrismSpec | str, first: GripperState, *, x0_m: float = 0.0,
                 angle0_rad: float | None = None, params: PhysicsParams | None = None,
                 sensor: StreamingSensor | None = None, drive: str = "current",
                 resync: bool = False, events: list[DriveEvent] | None = None,
                 observe: bool = True, observer: ObserverParams | None = None,
                 palm_width_m: float | None = None) -> None:
        #: the twin's object: the named one, its edges rounded as the real one's when the
        #: observer is told their radius (``ObserverParams.edge_radius_m``)
        base = resolve_object(obj)
        self.obj = base if base.edge_radius_m else \
            rounded_prism(base, (observer or ObserverParams()).edge_radius_m)
        width = float(first.palm_width_m)
        g = DEFAULT_GRIPPER
        if not (math.isfinite(width) and g.palm_width_min_m <= width <= g.palm_width_max_m):
            raise ValueError(f"measured palm width {width * 1e3:.1f} mm outside the hand's range")
        if drive not in self.DRIVES:
            raise ValueError(f"drive must be one of {self.DRIVES}, got {drive!r}")
        self.drive = drive
        palm = palm_width_m  # None: the world's own start, closed on the object
        if angle0_rad is None:  # with the observer: the angle the first width says
            angle0_rad = initial_angle_from_width(self.obj, first, params) if observe else None
            if angle0_rad is not None:
                palm = width  # the world starts as the hand stands, closed on the object
            angle0_rad = angle0_rad or 0.0
        #: the object's starting angle about its axis, rad
        self.angle0_rad = float(angle0_rad)
        #: the mirror image's twin (the same width, the other way round), mirrored beside this
        #: one until ``MIRROR_DECIDE_S``; then the one whose taxels fitted better is kept
        self._alt: Mirror | None = None
        self._sse = np.zeros(2)  # the two hypotheses' squared taxel residuals so far, N^2
        self._bases: list[np.ndarray | None] = [None, None, None]  # real, this, the mirror's
        #: whether the mirror image was kept (None: no choice was made)
        self.mirror_chosen: bool | None = None
        self.world = SimWorld(self.obj, x0_m=x0_m, angle0_rad=angle0_rad, palm_width_m=palm,
                              params=params)
        if drive == "compliant":
            self.world.soften_finger_surfaces(self.COMPLIANT_STIFFNESS_N_M,
                                              self.COMPLIANT_DAMPING_N_S_M)
        self.sensor = sensor or StreamingSensor(self.obj)
        self.sensor.obj = self.obj  # it senses the twin's object (a rounded one, if told)
        #: the observer that pulls the twin's object towards the real one (twinmode.observer);
        #: None: the object moves by the twin's physics alone
        self.observer = ObjectObserver(self.obj, self.sensor.array, self.sensor.calibration,
                                       observer, rate_hz=self.sensor.rate_hz) if observe \
            else None
        #: the observer's correction after the last tick (applied from the next one)
        self.correction = Correction()
        self.last: GripperState = first
        self.t0 = float(first.time_s)
        self.ticks = 0
        self.resync = resync
        #: the times (s since the first tick) at which the twin's object had left the grasp and
        #: was put back (``LOST_GRASP_RAD``; with the observer on)
        self.regrasps: list[float] = []
        from collections import deque

        self._held: deque = deque()  # (t, position, rotation) in the sensing finger's frame
        self.resynced_at: int | None = None  # the tick the object was re-synced at, if any
        self.resync_shift_m = 0.0
        #: the hardware's drive log (may grow while mirroring: a live gripper's list); the
        #: mirror applies each event when its simulated time reaches it
        self.events = events
        self._next_event = 0
        self._drives: dict[Finger, tuple[str, float, float]] = {}  # drive, goal torque, since s
        #: what the sensor model was given at the last tick: (theta_sensing, palm width,
        #: object position (3,), quaternion (4,), strip normal force) in SI units
        self.last_inputs: tuple = ()
        sym = self.obj.symmetry_rad
        if palm_width_m is None and palm is not None and observe \
                and math.radians(2.0) < self.angle0_rad < sym / 2 - math.radians(2.0):
            # held on its corners: the mirror image has the same width; mirror it too
            s = self.sensor
            self._alt = Mirror(self.obj, first, x0_m=x0_m, angle0_rad=sym - self.angle0_rad,
                               params=params, drive=drive, events=events, observe=observe,
                               observer=observer, palm_width_m=palm,
                               sensor=StreamingSensor(self.obj, s.array, s.calibration,
                                                      rate_hz=s.rate_hz))
            for m in (self, self._alt):  # each twin its own angle until the taxels choose
                if m.observer is not None:
                    m.observer.hold_angle = True

    @property
    def mirror_image(self) -> int:
        """As sessions record it: 1 the mirror image's twin was kept, 0 it was not, -1 no
        choice was made (a cylinder, a prism on a face or a corner, the observer off)."""
        return -1 if self.mirror_chosen is None else int(self.mirror_chosen)

    def close(self) -> None:
        self.world.close()
        if self._alt is not None:
            self._alt.close()
            self._alt = None

    #: The two mirror images of a prism held on its corners are told apart by how well each
    #: twin's predicted taxels fit the real ones over the grasp's first second (Table I's first
    #: phase: the fingers still, the object pressed; measured on held-out sessions, seeds
    #: 210-219: from 1 s on the choice no longer changed).
    MIRROR_DECIDE_S = 1.0
    #: ... or as soon as one twin's summed squared taxel misfit is this many times the other's,
    #: and at least ``MIRROR_MIN_SSE_N2`` (N^2 over the used taxels: a few ticks of 0.1 N
    #: misfits; assumption)
    MIRROR_RATIO = 3.0
    MIRROR_MIN_SSE_N2 = 0.1

    def _weigh_mirror(self, state: GripperState, pulling: Finger, real_raw, fresh: bool,
                      predicted: np.ndarray) -> np.ndarray | None:
        """Step the mirror image's twin beside this one, add both taxel misfits, and at
        ``MIRROR_DECIDE_S`` keep the better twin (this one, or the mirror image's, whose world,
        sensor and observer then become this mirror's). Returns the mirror image's prediction
        when it was kept (its tick, observer included, is done), else None."""
        alt = self._alt
        other = alt.step(state, pulling, real_raw, fresh=fresh)
        if real_raw is None or not np.isfinite(real_raw).all():
            return None
        used = list(self.sensor.array.params.used_channels)
        slope = self.sensor.calibration.slope_pa_per_n[used]
        streams = (np.asarray(real_raw, dtype=float), predicted, other)
        for i, x in enumerate(streams):
            if self._bases[i] is None:
                self._bases[i] = x[used].copy()
        real_n = (streams[0][used] - self._bases[0]) / slope
        for h in (0, 1):
            pred_n = (streams[h + 1][used] - self._bases[h + 1]) / slope
            self._sse[h] += float(np.sum((real_n - pred_n) ** 2))
        lo, hi = sorted(self._sse)
        clear = hi >= self.MIRROR_RATIO * lo and hi >= self.MIRROR_MIN_SSE_N2
        believed = self._believed_mirror(alt)
        if believed is not None:
            self.mirror_chosen = believed
        elif clear or state.time_s - self.t0 >= self.MIRROR_DECIDE_S:
            self.mirror_chosen = bool(self._sse[1] < self._sse[0])
        else:
            return None
        self._alt = None
        if not self.mirror_chosen:
            alt.close()
            if self.observer is not None:
                self.observer.hold_angle = False
            return None
        self.world.close()  # the mirror image's twin fitted better: it goes on
        for k in ("world", "sensor", "observer", "correction", "angle0_rad", "_drives",
                  "_next_event", "last_inputs", "regrasps", "_held"):
            setattr(self, k, getattr(alt, k))
        if self.observer is not None:
            self.observer.hold_angle = False
        return other

    def _believed_mirror(self, alt: Mirror) -> bool | None:
        """The observer's own choice between the two twins: once its belief is as narrow as
        for its first fix (``ObserverParams.place_sd_*``), the real object's angle against
        this twin's is nearer the mirror image's (True) or this twin's own (False). Its grid
        spans the whole period of the prism's symmetry, so both angles are among its cells,
        weighed by the taxels, the gap and the torque together. None: not narrow yet."""
        obs = self.observer
        est = None if obs is None else obs.last_estimate
        if est is None:
            return None
        _, m_a, sd_s, sd_a = est
        p = obs.params
        if sd_s > p.place_sd_along_m or sd_a > p.place_sd_angle_rad:
            return None
        sym = self.obj.symmetry_rad

        def wrap(a: float) -> float:
            return (a + sym / 2) % sym - sym / 2

        d = wrap(alt.angle0_rad - self.angle0_rad)
        return bool(abs(wrap(m_a - d)) < abs(wrap(m_a)))

    def __enter__(self) -> Mirror:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    #: Contact strong enough to locate the object from the taxels: 200 Pa above baseline on the
    #: strongest taxel of both streams (forty times the chip noise; assumption).
    RESYNC_PA = 200.0

    def step(self, state: GripperState, pulling: Finger, real_raw=None,
             fresh: bool = True) -> np.ndarray:
        """Advance to ``state`` (measured at tick k) and return the predicted raw readings (n,)
        Pa at that instant. With ``resync`` and ``real_raw`` (the real readings of the same
        tick), the first
        tick on which both the real and the predicted strip clearly feel the object re-syncs
        it: the object is shifted along the sensing finger by the difference between the real
        and the predicted centres of the readings (the same estimator on both streams, so the
        holes' offset cancels only if the twin's hole offset is the real one: the re-sync and
        the hole offset both shift the response along the strip, so a session re-synced this
        way cannot calibrate the hole offset; off by default), from the next tick on. Causal:
        tick k uses ticks <= k. ``fresh``: ``real_raw`` is a sample the observer has not seen
        (a loop faster than the taxels' 45 Hz repeats the newest one; the observer then
        waits)."""
        w = self.world
        dt = w.dt
        t_prev = self.last.time_s - self.t0
        t_now = state.time_s - self.t0
        span = max(t_now - t_prev, 1e-9)
        pushing = Finger.SENSING if pulling == Finger.RUBBER else Finger.RUBBER
        rate_theta = (state.theta_rad - self.last.theta_rad) / span
        rate_width = (state.palm_width_m - self.last.palm_width_m) / span
        n = max(0, int(round(t_now / dt)) - w.steps)
        for i in range(1, n + 1):
            a = min(1.0, (i * dt) / span) if n else 1.0
            theta = self.last.theta_rad + a * (state.theta_rad - self.last.theta_rad)
            width = self.last.palm_width_m + a * (state.palm_width_m - self.last.palm_width_m)
            if self.events is not None and self.drive == "current":
                self._apply_events(w.steps * dt)
                ahead = self._changing_before(t_now)
                for f in Finger:
                    self._drive_finger(f, theta, rate_theta, state, f in ahead)
            else:
                w.track_finger(pulling, float(theta[pulling]), float(rate_theta[pulling]))
                if self.drive == "current":
                    w.command_finger_torque(pushing, float(state.torque_nm[pushing]))
                else:  # both fingers to their measured angles; the rubber's compliance
                    w.track_finger(pushing, float(theta[pushing]), float(rate_theta[pushing]))
            w.track_palm(float(width), float(rate_width))
            w.step()
        self.last = state
        self.ticks += 1
        st = w.state()
        if self.observer is not None:
            st = self._keep_grasp(state, st, t_now)
        pos, quat = w.object_pose()
        force = w.surface_contacts(Finger.SENSING).total_n
        self.last_inputs = (float(st.theta_rad[Finger.SENSING]), float(st.palm_width_m), pos,
                            quat, float(force))
        predicted = self.sensor.step(*self.last_inputs)
        if self._alt is not None:
            chosen = self._weigh_mirror(state, pulling, real_raw, fresh, predicted)
            if chosen is not None:  # the mirror image's twin goes on: its tick is done
                return chosen
        if self.observer is not None and fresh:
            self._observe(state, st, pos, quat, force, real_raw)
        elif self.observer is not None:  # no new taxel sample since the last tick
            self.correction = Correction(sd_along_m=self.correction.sd_along_m,
                                         sd_angle_rad=self.correction.sd_angle_rad, fresh=0)
        if self.resync and real_raw is not None and self.resynced_at is None:
            self._maybe_resync(np.asarray(real_raw, dtype=float), predicted, st)
        return predicted

    def _keep_grasp(self, state: GripperState, st: GripperState, t_now: float) -> GripperState:
        """The twin's grasp against the measured one after a tick: while the twin's fingers are
        on the measured angles, the object's pose in the sensing finger's frame is kept; once a
        twin finger is ``LOST_GRASP_RAD`` off (the twin's object dropped out of a grasp the real
        hand still holds), the fingers are set back on the measured angles and the object where
        it was ``REGRASP_BACK_S`` before, at rest, and the observer's belief moves with it.
        Returns the world's state after it."""
        w = self.world
        off = float(np.max(np.abs(st.theta_rad - state.theta_rad)))
        if off <= self.HELD_RAD:  # kept as read (a tick's cost: two engine queries)
            held = self._held
            held.append((t_now, w.finger_surface_pose(Finger.SENSING), w.object_pose_raw()))
            while held and held[0][0] < t_now - self.HELD_HISTORY_S:
                held.popleft()
            return st
        if off < self.LOST_GRASP_RAD or not self._held:
            return st
        from scipy.spatial.transform import Rotation

        before = [h for h in self._held if h[0] <= t_now - self.REGRASP_BACK_S]
        _, (o_then, rot_then), (p_then, q_then) = before[-1] if before else self._held[0]
        p_local = (np.asarray(p_then) - o_then) @ rot_then
        r_local = rot_then.T @ Rotation.from_quat(q_then).as_matrix()
        pos, quat = w.object_pose()
        for f in Finger:
            w.reset_finger(f, float(state.theta_rad[f]), float(state.theta_dot_rad_s[f]))
        origin, rot = w.finger_surface_pose(Finger.SENSING)
        new_pos = origin + rot @ p_local
        new_mat = rot @ r_local
        w.place_object(new_pos, Rotation.from_matrix(new_mat).as_quat())
        # the observer's belief is of the real object against the twin's: the twin's moved
        along = float((new_pos - pos) @ rot[:, 2])
        turn = Rotation.from_matrix(new_mat @ Rotation.from_quat(quat).as_matrix().T)
        self.observer.object_moved(along, float(turn.as_rotvec()[1]))
        self._held.clear()
        self.regrasps.append(t_now)
        return w.state()

    def _observe(self, state: GripperState, st: GripperState, pos, quat, force: float,
                 real_raw) -> None:
        """The observer's correction after tick k, applied to the world at once: it acts from
        tick k+1 on (tick k's prediction is already made, from ticks < k's corrections)."""
        from twin.geometry import surface_frames

        pad = self.world.surface_contacts(Finger.RUBBER).total_n
        real = None if real_raw is None else np.asarray(real_raw, dtype=float)
        c = self.observer.update(state, st, np.asarray(pos), np.asarray(quat), force, pad, real)
        self.correction = c
        if c.along_m or c.angle_rad:
            _, rot = surface_frames(np.array([st.theta_rad[Finger.SENSING]]),
                                    np.array([st.palm_width_m]), Finger.SENSING)
            self.world.move_object(rot[0][:, 2] * c.along_m, c.angle_rad)

    #: A current-mode finger's measured current is trusted once it was read this long after
    #: the switch into current mode, s; before, the goal torque stands in (the servo's
    #: current loop and the bus' dead time: a few ms; assumption).
    CURRENT_SETTLE_S = 0.010

    def _apply_events(self, sim_t: float) -> None:
        ev = self.events
        while self._next_event < len(ev) and ev[self._next_event].time_s - self.t0 <= sim_t:
            e = ev[self._next_event]
            self._drives[e.finger] = (e.drive, e.torque_nm, e.time_s - self.t0)
            self._next_event += 1

    def _changing_before(self, t_now: float) -> set[Finger]:
        """The fingers whose drive changes again before ``t_now`` (s since the start)."""
        ev, out = self.events, set()
        i = self._next_event
        while i < len(ev) and ev[i].time_s - self.t0 <= t_now:
            out.add(ev[i].finger)
            i += 1
        return out

    def _drive_finger(self, f: Finger, theta, rate_theta, state: GripperState,
                      changes_later: bool) -> None:
        """Drive finger ``f`` for one physics step of the interval up to ``state``.

        In current mode the measured torque of ``state`` stands for the interval only when the
        finger was in current mode for the whole of it, from long enough before the read
        (``CURRENT_SETTLE_S``); before a switch out of current mode within the interval, the
        previous read's torque; just after a switch into it, the goal torque."""
        w = self.world
        drive, goal, since = self._drives.get(f, ("position", math.nan, 0.0))
        other = Finger.RUBBER if f == Finger.SENSING else Finger.SENSING
        held_since_read = since <= self.last.time_s - self.t0 - self.CURRENT_SETTLE_S
        if drive == "position" and held_since_read and \
                self._drives.get(other, ("position",))[0] == "off":
            # the other joint is held by its gearbox: nothing moves, so this servo (in position
            # mode at the last read too) keeps the load it had then (its measured torque) and
            # the squeeze stays, as on the robot
            w.command_finger_torque(f, float(self.last.torque_nm[f]))
        elif drive == "position":
            w.track_finger(f, float(theta[f]), float(rate_theta[f]))
        elif drive == "current":
            if changes_later:
                torque = float(self.last.torque_nm[f])
            elif state.time_s - self.t0 - since >= self.CURRENT_SETTLE_S or \
                    not math.isfinite(goal):
                torque = float(state.torque_nm[f])
            else:
                torque = goal
            w.command_finger_torque(f, torque)
        else:  # torque off: the gearbox holds the joint where it is (as the plant assumes)
            w.command_finger_position(f, float(w.state().theta_rad[f]),
                                      w.spec.servo.no_load_speed_rad_s)

    def _centre(self, raw: np.ndarray) -> float | None:
        a = self.sensor.array
        used = list(a.params.used_channels)
        excess = (raw - a.baselines_pa)[used]
        if not np.isfinite(excess).all() or excess.max() < self.RESYNC_PA:
            return None
        w = np.clip(excess, 0.0, None)
        return float((w * a.holes_m[used]).sum() / w.sum())

    def _maybe_resync(self, real: np.ndarray, predicted: np.ndarray, st) -> None:
        from twin.geometry import surface_frames

        c_real, c_pred = self._centre(real), self._centre(predicted)
        if c_real is None or c_pred is None:
            return
        shift = c_real - c_pred
        _, rot = surface_frames(np.array([st.theta_rad[Finger.SENSING]]),
                                np.array([st.palm_width_m]), Finger.SENSING)
        self.world.shift_object(rot[0][:, 2] * shift)  # along the strip (frame z axis)
        self.resynced_at, self.resync_shift_m = self.ticks - 1, shift

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.world.object_pose()


class SensorInputs:
    """What the taxel model is given at each tick (stage 0's inputs), kept with a session so
    that the sensor's parameters can be refitted without rerunning the physics
    (``etroll calibrate``): the sensing finger's angle (T,), the palm width (T,), the object's
    link-frame position (T, 3) and quaternion (T, 4), the strip's normal force (T,)."""

    def __init__(self, theta_sensing_rad, palm_width_m, object_pos_m, object_quat_xyzw,
                 strip_force_n) -> None:
        self.theta_sensing_rad = np.asarray(theta_sensing_rad, dtype=float)
        self.palm_width_m = np.asarray(palm_width_m, dtype=float)
        self.object_pos_m = np.asarray(object_pos_m, dtype=float)
        self.object_quat_xyzw = np.asarray(object_quat_xyzw, dtype=float)
        self.strip_force_n = np.asarray(strip_force_n, dtype=float)

    @classmethod
    def empty(cls, n: int) -> SensorInputs:
        return cls(np.zeros(n), np.zeros(n), np.zeros((n, 3)), np.tile([0, 0, 0, 1.0], (n, 1)),
                   np.zeros(n))

    def set(self, k: int, theta, width, pos, quat, force) -> None:
        self.theta_sensing_rad[k], self.palm_width_m[k] = theta, width
        self.object_pos_m[k], self.object_quat_xyzw[k] = pos, quat
        self.strip_force_n[k] = force

    def as_dict(self) -> dict[str, np.ndarray]:
        return {"theta_sensing": self.theta_sensing_rad, "palm_width": self.palm_width_m,
                "object_pos": self.object_pos_m, "object_quat": self.object_quat_xyzw,
                "strip_force": self.strip_force_n}


def pulling_by_phase(phase_names) -> list[Finger]:
    """Which finger pulls in each named phase (the Table I procedures' phases)."""
    from twin.procedure import PALM_STUDY, TABLE_I

    known = {p.name: p.pulling for p in (*TABLE_I.phases, *PALM_STUDY.phases)}
    missing = [n for n in phase_names if n not in known]
    if missing:
        raise ValueError(f"unknown phases {missing}: the mirror knows Table I's")
    return [known[n] for n in phase_names]


def replay(record: dict, params: PhysicsParams | None = None, sensor: StreamingSensor | None
           = None, rng: np.random.Generator | None = None, drive: str = "current",
           resync: bool = False, baselines_known: bool | None = None, observe: bool = True,
           observer: ObserverParams | None = None, x0_m: float | None = None) -> dict:
    """Mirror a recorded run (:func:`twin.io.read_roll_file` of an ``etroll hw run`` file):
    the predicted raw taxel readings at every tick, the simulated object pose, and the
    measured (real) readings beside them. Noise-free unless ``rng`` is given.
    ``baselines_known``: whether ``sensor``'s strip baselines are the real strip's (default:
    when a sensor is given, as ``etroll twin --params`` does; see
    :func:`estimate_initial_x0`). ``observe``: pull the twin's object towards the real one
    (:mod:`twinmode.observer`; the object then starts at the midpoint and the observer places
    it); ``observer``: its noise model. ``x0_m``: the object's known placement along the
    strip from the array midpoint, m (a jig put it there; ``etroll twin --x0-mm``): the twin's
    object starts there, and the session says its placement was known."""
    import json

    from twin.taxels import unit

    cfg = record["config"]
    obj = cfg["object_name"]
    phase_names = json.loads(record["phase_names"]) if isinstance(record.get("phase_names"),
                                                                   str) else None
    if phase_names is None:
        raise ValueError("the recording has no phase names")
    pulling = pulling_by_phase(phase_names)
    t, theta = record["t"], record["theta"]
    states = [GripperState(time_s=float(t[k]), theta_rad=np.asarray(theta[k]),
                           theta_dot_rad_s=np.asarray(record["theta_dot"][k]),
                           torque_nm=np.asarray(record["torque"][k]),
                           palm_width_m=float(record["palm_width"][k]),
                           palm_width_rate_m_s=float(record.get("palm_width_rate",
                                                                np.zeros(len(t)))[k]))
              for k in range(len(t))]
    if baselines_known is None:  # a given sensor is a fitted strip (etroll twin --params)
        baselines_known = sensor is not None
    array, calibration = unit()
    if sensor is None:  # at the recording's own rate (a live twin may tick faster than 45 Hz)
        sensor = StreamingSensor(obj, array, calibration, rng, with_drift=rng is not None,
                                 rate_hz=float(record.get("rate_hz", array.params.sample_rate_hz)))
    real = np.asarray(record["taxels"]["raw"], dtype=float)
    phase = np.asarray(record["phase"], dtype=int)
    # the rule the live twin follows: what was known at the first tick (causal)
    if x0_m is not None:
        if not (isinstance(x0_m, int | float) and math.isfinite(x0_m)
                and abs(x0_m) <= 0.05):
            raise ValueError(f"x0_m must be a finite placement within 50 mm of the array "
                             f"midpoint, m; got {x0_m!r}")
        x0 = float(x0_m)
    else:
        x0 = 0.0 if observe else estimate_initial_x0(real[0] if len(real) else None,
                                                      sensor.array,
                                                      baselines_known=baselines_known)
    predicted = np.zeros_like(real)
    inputs = SensorInputs.empty(len(t))
    corrections = np.zeros((len(t), len(OBSERVER_FIELDS)))
    events = record.get("drive_events")
    with Mirror(obj, states[0], x0_m=x0, params=params, sensor=sensor, drive=drive,
                resync=resync, events=list(events) if events is not None else None,
                observe=observe, observer=observer) as m:
        fresh = record.get("fresh")  # a live session's: which ticks brought a new sample
        for k, st in enumerate(states):
            predicted[k] = m.step(st, pulling[phase[k]], real[k],
                                  fresh=True if fresh is None else bool(fresh[k]))
            inputs.set(k, *m.last_inputs)
            corrections[k] = m.correction.as_row()
        reacquired = m.observer.reacquired if m.observer is not None else 0
    return {"t": np.asarray(t, dtype=float), "real_raw": real, "predicted_raw": predicted,
            "inputs": inputs, "states": states, "object_pos": inputs.object_pos_m,
            "object_quat": inputs.object_quat_xyzw, "x0_m": x0, "object": obj,
            # the twin's object's starting angle: the first width's (initial_angle_from_width)
            "angle0_rad": m.angle0_rad,
            # the prism's mirror image was mirrored beside it and kept (True) or not (False);
            # None: no choice (a cylinder, a prism on a face or a corner, the observer off)
            "mirror_chosen": m.mirror_chosen, "mirror_image": m.mirror_image,
            "calibration": sensor.calibration, "used_channels": sensor.array.params.used_channels,
            "rate_hz": float(record.get("rate_hz", sensor.rate_hz)), "phase": phase,
            "resynced_at": m.resynced_at, "resync_shift_m": m.resync_shift_m,
            # when the twin's object dropped out of a grasp that held the real one, and was put
            # back (s since the first tick; Mirror.LOST_GRASP_RAD)
            "regrasps": np.asarray(m.regrasps, dtype=float),
            "observer": corrections if observe else None, "reacquired": reacquired,
            "edge_radius_m": m.obj.edge_radius_m,
            # the object's track along the strip is known (a known placement, the twin's
            # physics from there) rather than placed by the taxels (the observer, or
            # estimate_initial_x0): only then can a calibration tell a hole offset from it
            "placement_known": x0_m is not None and not observe,
            "phase_names": phase_names, **({"drive_events": list(events)} if events is not None
                                           else {})}
