"""Characterising a taxel strip from a probe recording (``etroll sensor fit|show``).

Engine-free (no physics): a probe pressed at known positions along a strip, the strip's
readings, and a fit of the barometer model to them, written as a params TOML the twin loads
(:func:`twin.params.load_params`). The recording format, the model and the mapping onto the
twin are documented in ``docs/sensor_fit.md``; in short:

* the recording (:func:`read_recording`, ``recording.py``): ``t_s``, ``x_m``, ``force_n``
  and/or ``depth_m``, ``p0_pa .. pN_pa`` (CSV, or HDF5 with the same names), any number of
  taxels, any pitch;
* the model of taxel ``i`` (:func:`kernel`, :func:`relax_trace`, ``kernels.py``; the
  least-squares problem, ``model.py``)::

      p_i(t) = b_i + d_i (t - t_mid) + relax(g_i K(x(t) - c_i) L(t)) + noise, quantised, clipped

  with ``L`` the force (``g`` in Pa/N) or, with depth only, ``d_ref (depth / d_ref)^gamma``
  (``g`` in Pa/m: the secant gain at the recording's deepest press ``d_ref``), ``K`` a kernel of
  unit peak with the twin's far-field dip, ``(1 + a) f(u; w) - a f(u; 2.5 w)``, ``f`` one of
  :data:`FAMILIES` of full width at half maximum ``w``, and the twin's first-order relaxation
  (fraction ``r``, time constant ``tau``);
* the fit (:func:`fit_recording`, ``fit.py``): baselines, noise, quantum and saturation from the
  data directly (``prepare.py``); then, per kernel family (``family.py``), bounded least squares
  (scipy.optimize.least_squares) over the centres, the width, the shape, the dip and the
  relaxation, with each taxel's baseline, drift and gain solved in closed form inside (variable
  projection), residuals weighted by each taxel's noise; the families compared by BIC; one more
  fit with the twin's own kernel (a Gaussian with its fixed 2 % dip) gives the width, centres,
  gains and baselines written to ``[sensor]`` (with the selected family's relaxation).
  Uncertainties: one sd from the Jacobian of all residuals with respect to all parameters at
  the optimum (lower bounds: they assume independent residuals);
* the result (:class:`SensorFit`, ``result.py``): onto the twin, the report and the params TOML;
  its figure (:func:`plot_fit`, ``plots.py``); a params file shown beside the twin's default
  model (:func:`show_params`, ``show.py``); the command (``commands.py``).

Units: positions in the recording m, reported in mm; forces N; pressures Pa; time s.
"""

from twin.sensorfit.commands import cmd_sensor_fit, cmd_sensor_show, register
from twin.sensorfit.family import FamilyFit
from twin.sensorfit.fit import fit_recording
from twin.sensorfit.kernels import FAMILIES, effective_fwhm, kernel, relax_trace
from twin.sensorfit.plots import plot_fit
from twin.sensorfit.recording import Recording, read_recording, write_recording
from twin.sensorfit.result import SensorFit
from twin.sensorfit.show import show_params

__all__ = [
    "FAMILIES",
    "FamilyFit",
    "Recording",
    "SensorFit",
    "cmd_sensor_fit",
    "cmd_sensor_show",
    "effective_fwhm",
    "fit_recording",
    "kernel",
    "plot_fit",
    "read_recording",
    "register",
    "relax_trace",
    "show_params",
    "write_recording",
]
