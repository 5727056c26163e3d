"""Fitting the taxel model to a real strip: the sensor parameters that make the twin's predicted
raw traces match the measured ones (``etroll calibrate``), and optionally the contact friction.

One module a job:

* ``sessions.py``: twin sessions read (:func:`load_session`), split for a check
  (:func:`split_session`) and prepared for the fit (stage 0 once, the masks);
* ``model.py``: the strip parameters, their bounds and what identifies them, the twin's unit's
  pressure for a parameter vector, the stacked least-squares problem, the time alignment;
* ``fit.py``: the sensor fit (:func:`fit_sensor`) and its check (:func:`validate_fit`);
* ``result.py``: what a fit returns (:class:`CalibrationResult`): the metrics, the table, the
  params file;
* ``contact.py``: the contact fit (:func:`fit_contact`), the only module here that reaches the
  simulated world (it mirrors the sessions again); the others are engine-free.

What is fitted, from twin sessions (:func:`twinmode.session.save_session`, which keep the
sensor model's inputs per tick, so the physics is not rerun):

* per taxel, linear: the gain relative to the twin's unit (:func:`twin.taxels.unit`) and the
  baseline, Pa: for a fixed spatial kernel ``real = baseline + gain * unit_pressure``, solved in
  closed form inside the outer fit (variable projection); a taxel the sessions hardly load (its
  unit pressure never reaches ``LOADED_PA`` with the twin's defaults) keeps the unit's gain (1)
  and gets its baseline only, since its gain would only fit model error;
* for the strip, nonlinear (scipy.optimize.least_squares): the hole's offset along the strip
  from the package centre (the layout's ``hole_offset_m``), the kernel spread ``fwhm_along_m``,
  the relaxation fraction, and its time constant when the data identify it (see
  :func:`fit_sensor`).

The surface line loads depend only on a session's inputs and the rubber's foundation modulus,
so they are computed once per session; each evaluation redoes the spatial response
(:meth:`twin.sensor.BarometerArray.pressure_profile`) and the relaxation
(:func:`twin.sensor.relax`). Samples where the real trace is NaN, or pinned at the chip's floor
or ceiling (censored), are skipped. Residuals are in Pa, every channel weighted equally; the
channels in the nonlinear fit are the sessions' ``used_channels`` (the paper's ten), the others
get their gain and baseline afterwards with the strip parameters held.

Uncertainties: one standard deviation from the Jacobian of all residuals
with respect to all parameters at the optimum, ``sqrt(diag((J^T J)^-1)) * s`` with ``s`` the
residual sd (SSR / (N - p)), the variances widened by ``(1 + rho) / (1 - rho)``, ``rho`` the
residuals' lag-1 autocorrelation: the residuals of a real strip also hold model error,
correlated in time, which independent residuals would take for more information than there is.

Metrics (:mod:`twinmode.trace_metrics`, the one definition): the normalised RMSE of a channel is
its RMSE over the valid samples divided by the range (max - min) of its real trace; a channel
is loaded when that range reaches ``LOADED_PA``; a session's figure is the median over its loaded
used channels, and sessions pooled the median over all of theirs. "Before" is the twin's
defaults (``base_array``, by default the twin's unit), "after" the fit.

Params file (TOML, :meth:`CalibrationResult.save_params`, read by
:func:`twin.params.load_params`)::

    [sensor]
    source = "..."                # what wrote it
    fitted_on = ["a.h5", ...]     # the sessions fitted
    unit_seed = 2024              # the twin's unit the gains are relative to
    hole_offset_mm = 0.98         # hole offset along the strip from the package centre, mm
    fwhm_along_mm = 6.1           # kernel spread along the strip, mm
    relaxation_fraction = 0.03    # 1
    relaxation_tau_s = 2.5        # s
    gains = [...]                 # per taxel, relative to the twin's unit, 1
    baselines_pa = [...]          # per taxel, absolute, Pa
    # every value has an ``<name>_sd`` sibling: one standard deviation (nan: not identified)
    [fit]                         # informative, not read back
    [contact]                     # optional (etroll calibrate --fit-contact)
    identified = false            # whether the sessions told frictions apart
    strip_friction = 1.2          # 1; held at the twin's when not identified
    rubber_friction = 1.5         # 1
    # with <name>_sd siblings

Contact (:func:`fit_contact`): the sessions' joint states are mirrored again with both
frictions scaled over a grid, the real traces compared with the fitted sensor's prediction,
and a quadratic in log(scale) fitted to that profile. The mirror position-drives the pulling
finger and the palm, so friction shows only through slip, and rolls that do not slip do not
identify it: the profile is then flat or jumps about at the contact solver's level (as on the
emulated rolls of tests/test_calibrate.py), and the fit says "not identified" and holds the
twin's values.
"""

from twinmode.calibrate.contact import (
    CONTACT_GRID,
    CONTACT_IDENTIFIED_R2,
    CONTACT_IDENTIFIED_X_NOISE,
    CONTACT_NOISE_SCALES,
    ContactFit,
    fit_contact,
    profile_minimum,
)
from twinmode.calibrate.fit import REJECT_SD, fit_sensor, validate_fit
from twinmode.calibrate.model import (
    BOUNDS,
    FIT_GAIN_RANGE,
    IDENTIFIED_SD,
    MAX_LAG_S,
    NONLINEAR,
    PACKAGE_HALF_LENGTH_M,
    TAU_IDENTIFIED_REL_SD,
)
from twinmode.calibrate.result import CalibrationResult
from twinmode.calibrate.sessions import LOADED_PA, load_session, split_session

__all__ = [
    "BOUNDS",
    "CONTACT_GRID",
    "CONTACT_IDENTIFIED_R2",
    "CONTACT_IDENTIFIED_X_NOISE",
    "CONTACT_NOISE_SCALES",
    "FIT_GAIN_RANGE",
    "IDENTIFIED_SD",
    "LOADED_PA",
    "MAX_LAG_S",
    "NONLINEAR",
    "PACKAGE_HALF_LENGTH_M",
    "REJECT_SD",
    "TAU_IDENTIFIED_REL_SD",
    "CalibrationResult",
    "ContactFit",
    "fit_contact",
    "fit_sensor",
    "load_session",
    "profile_minimum",
    "split_session",
    "validate_fit",
]
