"""The contact fit (``etroll calibrate --fit-contact``, :func:`fit_contact`): the sessions'
joint states mirrored again with both frictions scaled over a grid, the real traces compared
with the fitted sensor's prediction, and a quadratic in log(scale) fitted to that residual
profile (:func:`profile_minimum`). The one part of the calibration that reaches the simulated
world (through :func:`twinmode.mirror.replay`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from twinmode.calibrate.sessions import prepare

if TYPE_CHECKING:
    from twinmode.calibrate.result import CalibrationResult

#: Friction scales tried for the profile (both frictions scaled together), log-spaced: on the
#: twin's strip 1.2 and rubber 1.5 they span 0.3-3.0, what rubber on PLA allows
#: (twin.params.FRICTION_RANGE), and a fit between them stays in it.
CONTACT_GRID = (0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0)
#: Scales a hair from 1 whose spread of residuals is the profile's own noise: the mirror's
#: physics is chaotic at the level of its contact solver, so two nearly equal frictions give
#: residuals as different as far-apart ones when friction does not matter.
CONTACT_NOISE_SCALES = (0.95, 1.0, 1.05)
#: The profile identifies friction when its range over CONTACT_GRID exceeds this many times
#: the noise spread, and a quadratic in log(scale) with its minimum inside the grid explains at
#: least CONTACT_IDENTIFIED_R2 of its variance (a profile that jumps about is solver noise).
CONTACT_IDENTIFIED_X_NOISE = 3.0
CONTACT_IDENTIFIED_R2 = 0.9


@dataclass
class ContactFit:
    """Friction fitted by mirroring the recorded joint states again at other frictions.

    ``scale``: the factor on both the twin's strip and rubber friction that best explains the
    real traces (with the fitted sensor held): the minimum of a quadratic in log(scale) through
    the profile, its one sd ``scale_sd`` from that quadratic's curvature
    (``var = 2 s^2 / SSR''``, s the residual sd). ``identified`` False when the profile is no
    steeper than its own noise (then ``scale`` is 1 and the sd nan). ``profile``: (scale, SSR)
    over the grid; ``noise``: the SSR spread between nearly equal scales;
    ``strip_friction``/``rubber_friction``: the values the scale gives."""

    scale: float
    scale_sd: float
    identified: bool
    strip_friction: float
    rubber_friction: float
    profile: list[tuple[float, float]]
    noise: float
    n_samples: int
    fit_r2: float = math.nan

    def values(self) -> dict[str, tuple[float, float]]:
        """{name: (value, sd)} as a params file's [contact] table holds them."""
        return {"strip_friction": (self.strip_friction, self.scale_sd * self.strip_friction),
                "rubber_friction": (self.rubber_friction, self.scale_sd * self.rubber_friction)}

    def summary(self) -> str:
        prof = ", ".join(f"x{s:g}: {v:.3g}" for s, v in self.profile)
        if not self.identified:
            return (f"friction not identified (held at the twin's: strip "
                    f"{self.strip_friction:.2f}, rubber {self.rubber_friction:.2f}): the "
                    f"residual profile over the friction scale ({prof} Pa^2) varies no more "
                    f"than between nearly equal frictions ({self.noise:.3g} Pa^2) or in no "
                    f"consistent way (quadratic R^2 {self.fit_r2:.2f}): the rolls did not "
                    "slip enough to tell frictions apart")
        return (f"friction x{self.scale:.2f} +- {self.scale_sd:.2f}: strip "
                f"{self.strip_friction:.2f}, rubber {self.rubber_friction:.2f} ({prof} Pa^2)")


def profile_minimum(grid, ssr, noise: float, n_samples: int
                    ) -> tuple[float, float, bool, float]:
    """(scale, sd, identified, R^2) from a residual profile ``ssr`` over ``grid`` (scales):
    a quadratic in log(scale) fitted by least squares (numpy.polyfit); identified when the
    profile's range exceeds ``CONTACT_IDENTIFIED_X_NOISE`` x ``noise``, the quadratic opens
    upward with its minimum inside the grid and explains ``CONTACT_IDENTIFIED_R2`` of the
    variance; sd from its curvature (``var = 2 s^2 / SSR''``, ``s^2 = SSR_min / (n - 1)``).
    Not identified: (1, nan, False, R^2)."""
    z = np.log(np.asarray(grid, dtype=float))
    values = np.asarray(ssr, dtype=float)
    if z.shape != values.shape or z.size < 3 or not np.isfinite(values).all():
        raise ValueError("the profile needs >= 3 finite values, one per scale")
    coef = np.polyfit(z, values, 2)
    a, b = float(coef[0]), float(coef[1])
    fit_r2 = 1.0 - float(np.sum((values - np.polyval(coef, z)) ** 2)) / max(
        float(np.sum((values - values.mean()) ** 2)), 1e-300)
    z_min = -b / (2 * a) if a > 0 else math.nan
    identified = bool(np.ptp(values) > CONTACT_IDENTIFIED_X_NOISE * max(noise, 1e-12)
                      and a > 0 and z[0] < z_min < z[-1] and fit_r2 >= CONTACT_IDENTIFIED_R2)
    if not identified:
        return 1.0, math.nan, False, fit_r2
    scale = math.exp(z_min)
    s2 = float(np.polyval(coef, z_min)) / max(n_samples - 1, 1)
    if not s2 > 0:  # the quadratic dips below zero there: no residual sd to scale by
        return scale, math.nan, True, fit_r2
    # d2 SSR / d scale^2 at the minimum of a quadratic in log(scale) is 2a / scale^2
    return scale, math.sqrt(2 * s2 / (2 * a / scale**2)), True, fit_r2


def fit_contact(records: list[dict], sensor: CalibrationResult, *,
                grid: tuple[float, ...] = CONTACT_GRID, base=None) -> ContactFit:
    """Fit the twin's contact friction to recorded runs (``records``: dicts
    :func:`twinmode.mirror.replay` takes, e.g. :func:`twinmode.session.as_record` of a session, with
    the run's drive log when it has one) given a fitted sensor: each record is mirrored again
    with both frictions scaled by each factor of ``grid`` (and of ``CONTACT_NOISE_SCALES``, for
    the profile's noise), and the real traces compared with the fitted sensor's prediction.
    The mirror drives the pulling finger and the palm, so friction acts only through slip;
    rolls without slip do not identify it, and the result says so (``identified``). The
    replays run without the observer (twinmode.observer), which would correct the very slip that
    friction decides."""
    from twin.world import PhysicsParams
    from twinmode.mirror import replay
    from urdf.spec import DEFAULT_GRIPPER

    if not records:
        raise ValueError("fit_contact needs at least one recorded run")
    grid = tuple(sorted(float(g) for g in grid))
    if len(grid) < 3 or not all(math.isfinite(g) and g > 0 for g in grid):
        raise ValueError("grid needs at least 3 finite scales > 0")
    base = base or PhysicsParams()
    base = replace(base, strip_friction=base.strip_friction or DEFAULT_GRIPPER.strip_friction,
                   rubber_friction=base.rubber_friction or DEFAULT_GRIPPER.rubber_friction)
    n_samples = 0

    def ssr(scale: float) -> float:
        nonlocal n_samples
        params = replace(base, strip_friction=base.strip_friction * scale,
                         rubber_friction=base.rubber_friction * scale)
        total, count = 0.0, 0
        for i, rec in enumerate(records):
            rep = replay(rec, params=params, observe=False)
            rep["name"] = str(rec.get("name", f"run {i}"))
            s = prepare(rep, sensor.base_array, i)
            r = (s.real - sensor.predict(s))[:, sensor.channels]
            ok = s.valid[:, sensor.channels]
            total += float(np.sum(r[ok] ** 2))
            count += int(ok.sum())
        n_samples = count
        return total

    profile = [(g, ssr(g)) for g in grid]
    near = [ssr(g) for g in CONTACT_NOISE_SCALES]
    noise = float(np.ptp(near))
    scale, sd, identified, fit_r2 = profile_minimum(grid, [v for _, v in profile], noise,
                                                    n_samples)
    return ContactFit(scale=scale, scale_sd=sd, identified=identified,
                      strip_friction=base.strip_friction * scale,
                      rubber_friction=base.rubber_friction * scale, profile=profile,
                      noise=noise, n_samples=n_samples, fit_r2=fit_r2)
