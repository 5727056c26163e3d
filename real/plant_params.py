"""What the emulated E-TRoll's plant is: its parameters (:class:`PlantParams`), which differ
from the twin's defaults (friction, the strip's per-taxel gains and hole offset, noise, the
servos' command dead time, and knobs the twin does not model), and the plant file that sets
them (:func:`load_plant_file`). The robot itself is :mod:`real.plant`.

Plant file (every key optional; units in the names)::

    [plant]
    object = "cylinder"          # any built-in object (urdf.spec.ALL_OBJECTS)
    x0_mm = 0.0                  # initial object centre along the strip from the array midpoint
                                 # (Table I step 1: at the midpoint; a placement error here
                                 # is, to the taxels, a hole offset: calibration absorbs it)
    angle0_deg = 0.0
    seed = 7                     # the plant's own random streams (strip, noise)
    object_friction = 1.0
    strip_friction = 1.1         # the twin's default: 1.2
    rubber_friction = 1.4        # the twin's default: 1.5
    taxel_gain_spread = 0.10     # the strip's per-taxel gains vary by this relative sd ...
    # taxel_gains = [1.0, ...]   # ... or are given, one per taxel (relative to the twin's unit)
    hole_offset_mm = 0.9         # the twin's default: 0.6 (urdf.spec.TaxelLayout)
    noise_pa = 6.0               # the twin's default: 5.0
    dead_time_ms = 3.0           # from a command reaching a servo to the joint acting on it
    physics_hz = 240.0
    # what the twin does not model (all off by default):
    rubber_stiffness_n_m = 3e4   # the finger surfaces' contact compliance (rigid if unset);
    rubber_damping_n_s_m = 30.0  #   E A / t of a 1 MPa, 3 mm rubber under a 50 x 2 mm line
    object_mass_scale = 1.0      # the object heavier or lighter than the twin's
    edge_radius_mm = 0.0         # the prism's edges rounded (a worn or printed edge)
    backlash_deg = 0.0           # the finger servos' gear backlash (dead band on reversal)
    servo_stiffness_nm_per_deg = 0  # the finger servos' compliance under load (0: stiff)
    return_delay_us = 0          # the servos' Return Delay Time (etroll hw setup sets 0; the
                                 #   factory's is 500); their Baud Rate is [hardware] baud
    [hardware]                   # the servo mapping, as real.hardware.HardwareConfig
    sensing_id = 1
    rubber_id = 2
    palm_id = 3
    baud = 1000000               # the servos' and the host's (any XM430 rate: factory 57600)
    palm_zero_width_mm = 100.0
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from real import control_table as ct
from real.hardware import HardwareConfig
from urdf.spec import ALL_OBJECTS


class PlantError(ValueError):
    """A bad plant file or value, said in one line."""


@dataclass(frozen=True)
class PlantParams:
    """The emulated robot's own parameters (see the module docstring)."""

    object: str = "cylinder"
    x0_m: float = 0.0
    angle0_rad: float = 0.0
    seed: int = 7
    object_friction: float = 1.0
    strip_friction: float = 1.1
    rubber_friction: float = 1.4
    taxel_gain_spread: float = 0.10
    taxel_gains: tuple[float, ...] | None = None
    hole_offset_m: float = 0.9e-3
    noise_pa: float = 6.0
    dead_time_s: float = 0.003
    physics_hz: float = 240.0
    rubber_stiffness_n_m: float | None = None
    rubber_damping_n_s_m: float = 30.0
    object_mass_scale: float = 1.0
    edge_radius_m: float = 0.0
    backlash_rad: float = 0.0
    servo_stiffness_nm_per_rad: float = 0.0
    return_delay_s: float = 0.0

    def __post_init__(self) -> None:
        if self.object not in ALL_OBJECTS:
            raise PlantError(f"plant object {self.object!r}: choose from {', '.join(ALL_OBJECTS)}")
        for name in ("object_friction", "strip_friction", "rubber_friction", "physics_hz"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise PlantError(f"plant {name} must be > 0, got {v!r}")
        for name in ("taxel_gain_spread", "noise_pa", "dead_time_s", "hole_offset_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise PlantError(f"plant {name} must be >= 0, got {v!r}")
        if self.dead_time_s > 0.1:
            raise PlantError("plant dead_time_ms must be at most 100 ms")
        for name in ("rubber_damping_n_s_m", "edge_radius_m", "backlash_rad",
                     "servo_stiffness_nm_per_rad"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise PlantError(f"plant {name} must be >= 0, got {v!r}")
        if self.rubber_stiffness_n_m is not None and not (
                isinstance(self.rubber_stiffness_n_m, int | float)
                and math.isfinite(self.rubber_stiffness_n_m) and self.rubber_stiffness_n_m > 0):
            raise PlantError(f"plant rubber_stiffness_n_m must be > 0, got "
                             f"{self.rubber_stiffness_n_m!r}")
        if not (isinstance(self.object_mass_scale, int | float)
                and math.isfinite(self.object_mass_scale) and 0.1 <= self.object_mass_scale <= 10):
            raise PlantError(f"plant object_mass_scale must be 0.1-10, got "
                             f"{self.object_mass_scale!r}")
        if self.edge_radius_m > 0.005:
            raise PlantError("plant edge_radius_mm must be at most 5 mm")
        if self.backlash_rad > math.radians(5.0):
            raise PlantError("plant backlash_deg must be at most 5 deg")
        rdt = self.return_delay_s / ct.RETURN_DELAY_UNIT_S
        if not (isinstance(self.return_delay_s, int | float) and math.isfinite(rdt)
                and 0 <= round(rdt) <= ct.BY_NAME["return_delay_time"].raw_range[1]
                and abs(rdt - round(rdt)) < 1e-6):
            raise PlantError(f"plant return_delay_us must be a multiple of 2 from 0 to 508, got "
                             f"{self.return_delay_s * 1e6:g}")

    @property
    def return_delay_time(self) -> int:
        """The servos' Return Delay Time register (address 9, 2 us a unit)."""
        return round(self.return_delay_s / ct.RETURN_DELAY_UNIT_S)

    def prism(self):
        """The plant's object: the named one, its edges rounded by ``edge_radius_m``
        (:func:`urdf.spec.rounded_prism`; the cylinder is unchanged)."""
        from urdf.spec import rounded_prism

        return rounded_prism(self.object, self.edge_radius_m)

    def physics(self):
        """The plant's physics (twin.world.PhysicsParams): its frictions, mass, rubber."""
        from twin.world import PhysicsParams

        return PhysicsParams(physics_hz=self.physics_hz, object_friction=self.object_friction,
                             strip_friction=self.strip_friction,
                             rubber_friction=self.rubber_friction,
                             object_mass_scale=self.object_mass_scale,
                             finger_contact_stiffness_n_m=self.rubber_stiffness_n_m,
                             finger_contact_damping_n_s_m=self.rubber_damping_n_s_m
                             if self.rubber_stiffness_n_m is not None else None)
        if not isinstance(self.seed, int) or self.seed < 0:
            raise PlantError(f"plant seed must be a whole number >= 0, got {self.seed!r}")
        if self.taxel_gains is not None and not all(
                isinstance(g, int | float) and math.isfinite(g) and g > 0
                for g in self.taxel_gains):
            raise PlantError("plant taxel_gains must be positive numbers")

    def strip(self):
        """The emulated robot's taxel strip (a BarometerArray) and its calibration: the twin's
        unit with this plant's gains, hole offset and noise; calibrated like the paper."""
        from twin.sensor import BarometerArray, calibrate
        from twin.taxels import unit

        base, _ = unit()
        p = base.params
        n = p.n_taxels
        rng = np.random.default_rng([self.seed, 1])
        if self.taxel_gains is not None:
            if len(self.taxel_gains) != n:
                raise PlantError(f"plant taxel_gains needs {n} values, got "
                                 f"{len(self.taxel_gains)}")
            rel = np.asarray(self.taxel_gains, dtype=float)
        else:
            rel = np.clip(1.0 + self.taxel_gain_spread * rng.standard_normal(n), 0.3, 3.0)
        layout = replace(p.layout, hole_offset_m=self.hole_offset_m)
        params = replace(p, layout=layout, noise_pa=self.noise_pa)
        array = BarometerArray(params, base.gains * rel, base.baselines_pa,
                               layout.holes_along_strip())
        return array, calibrate(array, np.random.default_rng([self.seed, 2]))


_PLANT_KEYS = {"object", "x0_mm", "angle0_deg", "seed", "object_friction", "strip_friction",
               "rubber_friction", "taxel_gain_spread", "taxel_gains", "hole_offset_mm",
               "noise_pa", "dead_time_ms", "physics_hz", "rubber_stiffness_n_m",
               "rubber_damping_n_s_m", "object_mass_scale", "edge_radius_mm", "backlash_deg",
               "servo_stiffness_nm_per_deg", "return_delay_us"}
_HARDWARE_KEYS = {"sensing_id", "rubber_id", "palm_id", "baud", "palm_zero_width_mm"}


def load_plant_file(path: str | Path | None) -> tuple[PlantParams, HardwareConfig]:
    """Plant parameters and the servo mapping from a TOML file (None: the defaults)."""
    if path is None:
        return PlantParams(), HardwareConfig()
    p = Path(path)
    if p.is_dir():
        raise PlantError(f"plant file {path} is a directory")
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise PlantError(f"plant file {path} not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise PlantError(f"plant file {path}: {e}") from None
    extra = set(data) - {"plant", "hardware"}
    if extra:
        raise PlantError(f"plant file {path}: unknown tables {sorted(extra)}")
    plant = dict(data.get("plant", {}))
    hw = dict(data.get("hardware", {}))
    for table, keys, name in ((plant, _PLANT_KEYS, "plant"), (hw, _HARDWARE_KEYS, "hardware")):
        bad = set(table) - keys
        if bad:
            raise PlantError(f"plant file {path}: unknown [{name}] keys {sorted(bad)}")
    kw: dict[str, Any] = {}
    scale = {"x0_mm": ("x0_m", 1e-3), "hole_offset_mm": ("hole_offset_m", 1e-3),
             "dead_time_ms": ("dead_time_s", 1e-3), "angle0_deg": ("angle0_rad", math.pi / 180),
             "edge_radius_mm": ("edge_radius_m", 1e-3),
             "backlash_deg": ("backlash_rad", math.pi / 180),
             "servo_stiffness_nm_per_deg": ("servo_stiffness_nm_per_rad", 180 / math.pi),
             "return_delay_us": ("return_delay_s", 1e-6)}
    try:
        for k, v in plant.items():
            if k in scale:
                name, s = scale[k]
                kw[name] = float(v) * s
            elif k == "taxel_gains":
                kw[k] = tuple(float(x) for x in v)
            else:
                kw[k] = v
        params = PlantParams(**kw)
        hkw: dict[str, Any] = {}
        for k, v in hw.items():
            if k == "palm_zero_width_mm":
                hkw["palm_zero_width_m"] = float(v) * 1e-3
            else:
                hkw[k] = int(v)
        hardware = HardwareConfig(**hkw)
        if hardware.baud not in ct.BAUD_RATES.values():
            raise PlantError(f"[hardware] baud {hardware.baud} is not an XM430 rate; choose from "
                             f"{', '.join(map(str, ct.BAUD_RATES.values()))}")
    except PlantError as e:
        raise PlantError(f"plant file {path}: {e}") from None
    except (TypeError, ValueError) as e:
        raise PlantError(f"plant file {path}: {e}") from None
    return params, hardware
