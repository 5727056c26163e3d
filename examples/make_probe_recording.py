"""A probe recording of a known strip, synthesised with the twin's own barometer model
(twin.sensor), then fitted by ``etroll sensor fit`` to show what comes back.

The strip is not the twin's: eight taxels at a 6.0 mm pitch, a 5.0 mm kernel, holes 0.4-1.4 mm
off their packages (each its own), gains 5.4-7.7 kPa/N, 5 % relaxation with tau = 1.8 s, the
chip's 5 Pa noise and 0.16 Pa quantum, a 110 kPa ceiling. The rig steps the probe every 1 mm
along the strip (presses of 0.3 and 0.6 N, 0.6 s each, measured by a load cell with 1 mN of
noise), holds 8 s on two taxels, and presses 1.6 N twice (saturation), at 20 Hz; its x axis
has its own origin (the first package at 12 mm), and the file says where the packages are
(``# packages_mm = ...``), which locates the hole offsets.

    python examples/make_probe_recording.py                    # synthesise, fit, compare
    python examples/make_probe_recording.py --out examples/probe_recording.csv   # the file
    etroll sensor fit examples/probe_recording.csv --out sensor.toml --plot fit.png
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from twin.sensor import BarometerArray, BarometerParams, relax

HERE = Path(__file__).resolve().parent
COMMITTED = HERE / "probe_recording.csv"
RATE_HZ = 20.0
PITCH_M = 6.0e-3
N = 8
FIRST_PACKAGE_M = 12.0e-3  # in the rig's x frame
HOLE_OFFSETS_M = np.array([0.9, 1.3, 0.4, 1.1, 0.7, 1.4, 0.6, 1.0]) * 1e-3
GAINS_PA_PER_N = np.array([6600, 5400, 7200, 5700, 6300, 5100, 7700, 6000.0])
BASELINES_PA = np.array([101630, 101830, 101640, 100980, 101860, 101680, 101290, 101730.0])
FWHM_M = 5.0e-3
RELAXATION = (0.05, 1.8)


def known_strip() -> BarometerArray:
    """The strip, in the rig's x frame (the model's positions are along the strip)."""
    p = BarometerParams.strip(N, PITCH_M, fwhm_along_m=FWHM_M,
                              relaxation_fraction=RELAXATION[0], relaxation_tau_s=RELAXATION[1],
                              noise_pa=5.0)
    packages = FIRST_PACKAGE_M + PITCH_M * np.arange(N)
    return BarometerArray(p, GAINS_PA_PER_N / p.gain_pa_per_n, BASELINES_PA,
                          packages + HOLE_OFFSETS_M)


def protocol() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rig's presses: (t s, x m, force N)."""
    dt = 1.0 / RATE_HZ
    parts = []

    def press(x_m: float, force_n: float, hold_s: float) -> None:
        rest, ramp, hold = (int(round(s * RATE_HZ)) for s in (0.3, 0.2, hold_s))
        f = np.concatenate([np.zeros(rest), np.linspace(0, 1, ramp, endpoint=False),
                            np.ones(hold), np.linspace(1, 0, ramp, endpoint=False)]) * force_n
        parts.append((np.full(f.size, x_m), f))

    packages = FIRST_PACKAGE_M + PITCH_M * np.arange(N)
    for j, x in enumerate(np.arange(packages[0] - 12e-3, packages[-1] + 12e-3 + 1e-9, 1e-3)):
        press(float(x), (0.3, 0.6)[j % 2], 0.6)
    holes = packages + HOLE_OFFSETS_M
    for k in (2, 5):
        press(float(holes[k]), 0.5, 8.0)
    for k in (1, 6):
        press(float(holes[k]), 1.6, 0.6)
    press(float(packages[0] - 12e-3), 0.0, 1.0)
    x = np.concatenate([p[0] for p in parts])
    f = np.concatenate([p[1] for p in parts])
    return dt * np.arange(x.size), x, f


def synthesise(seed: int = 7):
    """(t, x, measured force, raw (T, N)) from the known strip."""
    rng = np.random.default_rng(seed)
    strip = known_strip()
    t, x, f = protocol()
    pressure = np.array([strip.pressure_points(np.array([[xi, 0.0]]), np.array([fi]))
                         for xi, fi in zip(x, f, strict=True)])
    pressure = relax(pressure, strip.params, RATE_HZ)
    raw = strip.digitize(pressure, rng)
    measured_force = f + rng.normal(0.0, 1e-3, f.size)
    return t, x, measured_force, raw


def write(path: Path) -> Path:
    from twin.sensorfit import write_recording

    t, x, f, raw = synthesise()
    packages_mm = (FIRST_PACKAGE_M + PITCH_M * np.arange(N)) * 1e3
    comment = ("E-TRoll Twin example probe recording (examples/make_probe_recording.py):\n"
               "a known strip synthesised with the twin's barometer model (twin.sensor).\n"
               f"truth: pitch {PITCH_M * 1e3:g} mm, kernel fwhm {FWHM_M * 1e3:g} mm (Gaussian, "
               "2 % dip), relaxation "
               f"{RELAXATION[0]:g} with tau {RELAXATION[1]:g} s, noise 5 Pa, quantum 0.16 Pa\n"
               "truth: hole offsets mm " + " ".join(f"{v * 1e3:g}" for v in HOLE_OFFSETS_M)
               + "\ntruth: gains Pa/N " + " ".join(f"{v:g}" for v in GAINS_PA_PER_N)
               + "\ntruth: baselines Pa " + " ".join(f"{v:g}" for v in BASELINES_PA))
    return write_recording(path, t, x, raw, force_n=f, meta={"packages_mm": packages_mm},
                           comment=comment)


def compare_with_committed(path: Path) -> str:
    if not COMMITTED.exists():
        return f"{COMMITTED.name} not in the repository"
    a, b = path.read_text().splitlines(), COMMITTED.read_text().splitlines()
    diff = sum(x != y for x, y in zip(a, b, strict=False)) + abs(len(a) - len(b))
    return (f"identical to the committed {COMMITTED.name}" if diff == 0 else
            f"{diff} of {len(b)} lines differ from the committed {COMMITTED.name} (another "
            "numpy or libm: regenerate it with --out)")


def report(path: Path) -> None:
    from twin.sensorfit import fit_recording

    fit = fit_recording(path)
    b = fit.best_fit
    holes_mm = (FIRST_PACKAGE_M + PITCH_M * np.arange(N) + HOLE_OFFSETS_M) * 1e3
    live = fit.live
    print(f"fitted {path.name}: kernel {fit.best} (BIC), pitch {fit.pitch_mm:.3f} mm "
          f"(true {PITCH_M * 1e3:g}), fwhm {b.fwhm_mm:.3f} mm (true {FWHM_M * 1e3:g}), "
          f"relaxation {b.relax_fraction:.4f} / {b.relax_tau_s:.3f} s (true {RELAXATION[0]:g} / "
          f"{RELAXATION[1]:g} s)")
    print("taxel  centre err mm  hole offset mm (true)  gain Pa/N (true)   baseline Pa (true)")
    for k, c in enumerate(live):
        print(f"p{c}     {b.centres_mm[k] - holes_mm[c]:+10.4f}  {fit.hole_offsets_mm[k]:8.3f} "
              f"({HOLE_OFFSETS_M[c] * 1e3:.3f})     {b.gains[k]:8.1f} ({GAINS_PA_PER_N[c]:.0f})"
              f"   {b.baselines_pa[k]:10.1f} ({BASELINES_PA[c]:.0f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=None,
                    help="write the recording here (e.g. examples/probe_recording.csv); "
                    "default: a temporary file, compared with the committed one")
    ap.add_argument("--no-fit", action="store_true", help="only write the recording")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.out or Path(tmp) / "probe_recording.csv"
        write(path)
        size = path.stat().st_size
        print(f"synthesised {path} ({size / 1024:.0f} KB)"
              + ("" if args.out else f": {compare_with_committed(path)}"))
        if not args.no_fit:
            report(path)


if __name__ == "__main__":
    main()
