"""What an augmented dataset varies, and how each roll's parameters follow from (seed, index).

A config comes from defaults (the paper's 90 rolls), a TOML file and CLI flags, in that order.
TOML keys (all optional)::

    seed = 0
    per_class = 30
    objects = ["cylinder", "hexagon", "square"]   # any of urdf.spec.ALL_OBJECTS
    palm = "dynamic"
    x_range_mm = 20.0          # initial position, uniform, centred on the array midpoint
    random_angle = true        # initial angle uniform over the prism's symmetry period
    object_friction = [1.0, 1.0]   # [low, high], uniform; equal ends = fixed
    strip_friction = [1.2, 1.2]
    rubber_friction = [1.5, 1.5]
    mass_scale = [1.0, 1.0]
    push_torque_nm = [0.10, 0.10]
    noise_pa = [5.0, 5.0]
    taxel_gain_spread = 0.0        # extra relative sd of each taxel's gain, per roll
    taxel_offset_sd_pa = 0.0       # extra baseline offset sd, per roll
    hole_offset_tolerance_mm = 0.0 # sd of each hole's position, per roll
    params = "params.toml"         # calibrated parameters (etroll calibrate), relative to this
                                   # file: every roll is sensed with the fitted strip, and its
                                   # [contact] frictions replace strip_friction/rubber_friction
                                   # unless this file sets those itself
    params_spread = 0.0            # K: each roll draws the calibrated values from normals with
                                   # sd = K x the file's sd (0: the calibrated values exactly)

    [[custom_objects]]             # user-supplied convex prisms, added as classes
    name = "heptagon"
    sides = 7                      # a regular polygon ...
    inscribed_diameter_mm = 30.0
    height_mm = 50.0
    # vertices_mm = [[-15, -10], [15, -10], [0, 20]]   # ... or any convex CCW polygon
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from augment.params import CalibratedParams, params_stream
from urdf.spec import ALL_OBJECTS, PrismSpec


class ConfigError(ValueError):
    """A bad configuration value, said in one line."""


@dataclass(frozen=True)
class Range:
    """A uniform range [lo, hi]; lo == hi is a constant."""

    lo: float
    hi: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)) or self.hi < self.lo:
            raise ConfigError(f"range [{self.lo}, {self.hi}] must be finite with low <= high")

    def draw(self, rng: np.random.Generator) -> float:
        u = rng.random()  # always one draw, so toggling a range never shifts the others
        return self.lo + (self.hi - self.lo) * u

    @classmethod
    def of(cls, value: Any, name: str) -> Range:
        if isinstance(value, Range):
            return value
        if isinstance(value, int | float):
            return cls(float(value), float(value))
        if isinstance(value, list | tuple) and len(value) == 2 and \
                all(isinstance(v, int | float) for v in value):
            return cls(float(value[0]), float(value[1]))
        raise ConfigError(f"{name} must be a number or [low, high], got {value!r}")


def _fixed(name: str) -> Range:
    """The simulation's default for a sampled parameter, as a constant range."""
    from dataclasses import fields as dc_fields

    if name == "object_friction":
        value = next(f.default for f in dc_fields(PrismSpec) if f.name == "friction")
    elif name in ("strip_friction", "rubber_friction"):
        from urdf.spec import DEFAULT_GRIPPER

        value = getattr(DEFAULT_GRIPPER, name)
    elif name == "push_torque_nm":
        from twin.procedure import TABLE_I

        value = TABLE_I.push_torque_nm
    else:
        from twin.sensor import BarometerParams

        value = BarometerParams().noise_pa
    return Range(float(value), float(value))


@dataclass(frozen=True)
class AugmentConfig:
    """One dataset's generator settings; with (seed, index) it fixes every roll."""

    seed: int = 0
    per_class: int = 30  # paper III-C: 30 rolls per object
    objects: tuple[str, ...] = ("cylinder", "hexagon", "square")
    custom_objects: tuple[PrismSpec, ...] = ()
    palm: str = "dynamic"
    x_range_m: float = 0.020  # paper III-C: within 20 mm centred on the array midpoint
    random_angle: bool = True  # paper III-C: "at a random angle"
    # Defaults: the simulation's own values, from their one source each (urdf.spec for the
    # surfaces, Table I for the pushing torque, the sensor model for the noise).
    object_friction: Range = field(default_factory=lambda: _fixed("object_friction"))
    strip_friction: Range = field(default_factory=lambda: _fixed("strip_friction"))
    rubber_friction: Range = field(default_factory=lambda: _fixed("rubber_friction"))
    mass_scale: Range = field(default_factory=lambda: Range(1.0, 1.0))
    push_torque_nm: Range = field(default_factory=lambda: _fixed("push_torque_nm"))
    noise_pa: Range = field(default_factory=lambda: _fixed("noise_pa"))
    taxel_gain_spread: float = 0.0
    taxel_offset_sd_pa: float = 0.0
    hole_offset_tolerance_m: float = 0.0
    # Calibrated parameters (augment.params), held by value; their [contact] frictions, if any,
    # supersede the friction ranges above (build_config sets those ranges to the calibrated
    # values, and leaves out a friction the config file sets itself).
    params: CalibratedParams | None = None
    params_spread: float = 0.0  # K: sd = K x the params file's sd, per roll (0: exact values)

    def __post_init__(self) -> None:
        from twin.controllers import PALM_CONTROLLERS

        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a whole number >= 0, got {self.seed!r}")
        if not isinstance(self.per_class, int) or self.per_class < 1:
            raise ConfigError(f"per_class must be a whole number >= 1, got {self.per_class!r}")
        for name in self.objects:
            if name not in ALL_OBJECTS:
                raise ConfigError(f"unknown object {name!r}; choose from {', '.join(ALL_OBJECTS)}"
                                  " or add it under [[custom_objects]]")
        names = [c.name for c in self.classes]
        if len(set(names)) != len(names):
            raise ConfigError(f"object names must be unique, got {names}")
        if not self.classes:
            raise ConfigError("no objects to roll")
        if self.palm not in PALM_CONTROLLERS:
            raise ConfigError(f"palm must be one of {', '.join(PALM_CONTROLLERS)}")
        if not 0 <= self.x_range_m <= 0.04:
            raise ConfigError("x_range_mm must be within 0-40 mm")
        for f in ("object_friction", "strip_friction", "rubber_friction", "mass_scale",
                  "push_torque_nm"):
            r = getattr(self, f)
            if r.lo <= 0:
                raise ConfigError(f"{f} must be > 0")
        if self.push_torque_nm.hi > 4.1:
            raise ConfigError("push_torque_nm above the XM430's 4.1 N m stall torque")
        if self.noise_pa.lo < 0 or min(self.taxel_gain_spread, self.taxel_offset_sd_pa,
                                       self.hole_offset_tolerance_m) < 0:
            raise ConfigError("noise and spreads must be >= 0")
        k = self.params_spread
        if isinstance(k, bool) or not isinstance(k, int | float) or not math.isfinite(k) or k < 0:
            raise ConfigError(f"params_spread must be a finite number >= 0, got {k!r}")
        object.__setattr__(self, "params_spread", float(k))
        if self.params is not None and not isinstance(self.params, CalibratedParams):
            raise ConfigError("params must be augment.params.CalibratedParams (use build_config)")
        if self.params is None and self.params_spread > 0:
            raise ConfigError("params_spread needs params (--params): a params file to "
                              "randomise around")

    @property
    def classes(self) -> tuple[PrismSpec, ...]:
        return tuple(ALL_OBJECTS[n] for n in self.objects) + tuple(self.custom_objects)

    @property
    def n_rolls(self) -> int:
        return self.per_class * len(self.classes)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (stored in every dataset as JSON). Without params, the keys ``params``
        and ``params_spread`` are left out, so such a config keeps the digest it had before
        they existed; with params, ``params`` holds the file's content (the values)."""
        d = asdict(self)
        if self.params is None:
            del d["params"], d["params_spread"]
        else:
            d["params"] = self.params.to_dict()
        return d

    def digest(self) -> str:
        """Identity of the dataset's content: every roll follows from it (so the params file's
        values count, where it was read from does not)."""
        d = self.to_dict()
        if "params" in d:
            d["params"] = {k: v for k, v in d["params"].items() if k != "file"}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    def sensor(self):
        """The dataset's sensor unit and its calibration (twin.sensor BarometerArray and
        Calibration): the calibrated strip at its calibrated values (params), or the project's
        unit (twin.taxels.unit). Each roll's unit varies around it (:func:`roll_sensor`)."""
        if self.params is not None:
            return self.params.array(), self.params.calibration()
        from twin.taxels import unit

        return unit()

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AugmentConfig:
        """From the dict :meth:`to_dict` wrote (stored in every dataset)."""
        d = dict(d)
        for f in ("object_friction", "strip_friction", "rubber_friction", "mass_scale",
                  "push_torque_nm", "noise_pa"):
            if f in d:
                v = d[f]
                d[f] = Range(v["lo"], v["hi"]) if isinstance(v, dict) else Range.of(v, f)
        d["objects"] = tuple(d.get("objects", ()))
        d["custom_objects"] = tuple(_prism_from_stored(c) for c in d.get("custom_objects", ()))
        if d.get("params") is not None:
            d["params"] = CalibratedParams.from_dict(d["params"])
        return cls(**d)


def _prism_from_stored(c: dict[str, Any]) -> PrismSpec:
    c = dict(c)
    if c.get("vertices_m") is not None:
        c["vertices_m"] = tuple(tuple(v) for v in c["vertices_m"])
    c["rgba"] = tuple(c.get("rgba", (0.85, 0.55, 0.15, 1.0)))
    return PrismSpec(**c)


_TOML_KEYS = {"seed", "per_class", "objects", "palm", "x_range_mm", "random_angle",
              "object_friction", "strip_friction", "rubber_friction", "mass_scale",
              "push_torque_nm", "noise_pa", "taxel_gain_spread", "taxel_offset_sd_pa",
              "hole_offset_tolerance_mm", "custom_objects", "params", "params_spread"}


def _custom_object(d: dict[str, Any]) -> PrismSpec:
    allowed = {"name", "sides", "inscribed_diameter_mm", "height_mm", "vertices_mm", "infill",
               "friction"}
    extra = set(d) - allowed
    if extra:
        raise ConfigError(f"custom object: unknown keys {sorted(extra)}")
    if "name" not in d:
        raise ConfigError("custom object needs a name")
    kw: dict[str, Any] = {"name": str(d["name"])}
    if "vertices_mm" in d:
        try:
            kw["vertices_m"] = tuple((float(x) * 1e-3, float(z) * 1e-3)
                                     for x, z in d["vertices_mm"])
        except (TypeError, ValueError):
            raise ConfigError(f"custom object {d['name']!r}: vertices_mm must be [[x, z], ...]"
                              ) from None
        kw["sides"] = len(kw["vertices_m"])
    else:
        kw["sides"] = int(d.get("sides", 0))
        kw["inscribed_diameter_m"] = float(d.get("inscribed_diameter_mm", 30.0)) * 1e-3
    kw["height_m"] = float(d.get("height_mm", 50.0)) * 1e-3
    for k in ("infill", "friction"):
        if k in d:
            kw[k] = float(d[k])
    if kw["name"] in ALL_OBJECTS:
        raise ConfigError(f"custom object name {kw['name']!r} is taken by a built-in object")
    try:
        return PrismSpec(**kw)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def config_from_toml(path: str | Path) -> dict[str, Any]:
    """Keyword arguments for :class:`AugmentConfig` from a TOML file (mm converted to m)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config file {path} is a directory")
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} not found") from None
    except OSError as e:
        raise ConfigError(f"config file {path}: {e.strerror or e}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file {path}: {e}") from None
    extra = set(data) - _TOML_KEYS
    if extra:
        raise ConfigError(f"config file {path}: unknown keys {sorted(extra)}")
    try:
        kw = _convert(data)
    except (TypeError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise ConfigError(f"config file {path}: {e}") from None
        raise ConfigError(f"config file {path}: a value has the wrong type ({e})") from None
    if "params" in data:  # relative to the config file
        if not isinstance(data["params"], str) or not data["params"]:
            raise ConfigError(f"config file {path}: params must be a file name (a string)")
        kw["params"] = str(p.parent / data["params"])
    return kw


def _convert(data: dict[str, Any]) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    for k, v in data.items():
        if k == "x_range_mm":
            kw["x_range_m"] = float(v) * 1e-3
        elif k == "hole_offset_tolerance_mm":
            kw["hole_offset_tolerance_m"] = float(v) * 1e-3
        elif k == "custom_objects":
            if not isinstance(v, list):
                raise ConfigError("custom_objects must be an array of tables")
            kw["custom_objects"] = tuple(_custom_object(c) for c in v)
        elif k == "objects":
            if not isinstance(v, list):
                raise ConfigError("objects must be a list of names")
            kw["objects"] = tuple(str(x) for x in v)
        elif k == "random_angle":
            if not isinstance(v, bool):
                raise ConfigError("random_angle must be true or false")
            kw[k] = v
        elif k in ("object_friction", "strip_friction", "rubber_friction", "mass_scale",
                   "push_torque_nm", "noise_pa"):
            kw[k] = Range.of(v, k)
        elif k == "params":
            pass  # a path: resolved by config_from_toml
        else:
            kw[k] = v
    return kw


def build_config(toml_path: str | None = None, **overrides: Any) -> AugmentConfig:
    """Defaults, then the TOML file, then the non-None overrides (CLI flags). ``params`` (a
    path, or :class:`CalibratedParams`) is read whole; its ``[contact]`` frictions set the
    strip/rubber friction ranges to the calibrated values unless the TOML file or an override
    sets that range itself (then the config wins and the friction is left out of the params)."""
    kw = config_from_toml(toml_path) if toml_path else {}
    kw.update({k: v for k, v in overrides.items() if v is not None})
    if "params" in kw:
        kw["params"] = _load_params(kw["params"], kw)
    elif "params_spread" in kw:
        raise ConfigError("params_spread (--params-spread) needs params (--params): a params "
                          "file to randomise around")
    known = {f.name for f in fields(AugmentConfig)}
    unknown = set(kw) - known
    if unknown:
        raise ConfigError(f"unknown settings {sorted(unknown)}")
    try:
        return AugmentConfig(**kw)
    except TypeError as e:
        raise ConfigError(str(e)) from None


def _load_params(source: Any, kw: dict[str, Any]) -> CalibratedParams:
    """The params of ``source`` (a path or CalibratedParams), with the frictions the config
    sets itself left out; the others become the config's (constant) friction ranges."""
    if isinstance(source, CalibratedParams):
        params = source
    elif isinstance(source, str | Path):
        try:
            params = CalibratedParams.from_file(source)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    else:
        raise ConfigError(f"params must be a params file, got {source!r}")
    params = params.without_contact([name for name in params.contact_values if name in kw])
    for name, value in params.contact_values.items():
        kw[name] = Range(value, value)
    return params


# ------------------------------------------------------------------ per-roll parameters
#: Names and units of the scalar parameters sampled for every roll, in draw order.
SAMPLED = (("x0_m", "m"), ("angle0_rad", "rad"), ("object_friction", "1"),
           ("strip_friction", "1"), ("rubber_friction", "1"), ("mass_scale", "1"),
           ("push_torque_nm", "N m"), ("noise_pa", "Pa"))


@dataclass(frozen=True)
class RollSample:
    index: int
    label: int
    prism: PrismSpec
    values: dict[str, float]
    sensor_seed: np.random.SeedSequence  # the sensor-unit variation stream
    seed: int = 0
    # with params: this roll's calibrated values (CalibratedParams.draw; frictions also in
    # ``values``), drawn from the first child of the sensor-unit stream (augment.params)
    strip: dict[str, Any] | None = None

    def roll_config(self, cfg: AugmentConfig):
        """The :class:`twin.roll.RollConfig` of this roll (``etroll roll --seed S --index I``
        with the same settings builds the same one)."""
        from twin.roll import RollConfig
        from twin.world import PhysicsParams

        v = self.values
        physics = PhysicsParams(object_friction=v["object_friction"],
                                strip_friction=v["strip_friction"],
                                rubber_friction=v["rubber_friction"],
                                object_mass_scale=v["mass_scale"])
        builtin = ALL_OBJECTS.get(self.prism.name) == self.prism
        return RollConfig(object_name=self.prism.name, x0_m=v["x0_m"],
                          angle0_rad=v["angle0_rad"], palm=cfg.palm, seed=cfg.seed,
                          index=self.index, physics=physics, push_torque_nm=v["push_torque_nm"],
                          custom_object=None if builtin else self.prism)


def sample_roll(cfg: AugmentConfig, index: int) -> RollSample:
    """Everything random about roll ``index``, from (cfg.seed, index) alone: independent of
    worker count, order and backend. Classes are interleaved, so any prefix is balanced."""
    if not 0 <= index < cfg.n_rolls:
        raise IndexError(f"roll index {index} outside 0..{cfg.n_rolls - 1}")
    classes = cfg.classes
    label = index % len(classes)
    prism = classes[label]
    from twin.procedure import draw_initial_pose
    from twin.seeds import roll_streams

    pose_ss, sensor_ss, _noise = roll_streams(cfg.seed, index)
    rng = np.random.default_rng(pose_ss)
    x0, angle0 = draw_initial_pose(prism, rng, cfg.x_range_m, cfg.random_angle)
    v = {
        "x0_m": x0,
        "angle0_rad": angle0,
        "object_friction": cfg.object_friction.draw(rng),
        "strip_friction": cfg.strip_friction.draw(rng),
        "rubber_friction": cfg.rubber_friction.draw(rng),
        "mass_scale": cfg.mass_scale.draw(rng),
        "push_torque_nm": cfg.push_torque_nm.draw(rng),
        "noise_pa": cfg.noise_pa.draw(rng),
    }
    strip = None
    if cfg.params is not None:
        strip = cfg.params.draw(cfg.params_spread, np.random.default_rng(params_stream(sensor_ss)))
        for name in cfg.params.contact_values:  # the calibrated frictions supersede the ranges
            v[name] = strip.pop(name)
    return RollSample(index=index, label=label, prism=prism, values=v, sensor_seed=sensor_ss,
                      seed=cfg.seed, strip=strip)


def roll_sensor(cfg: AugmentConfig, s: RollSample):
    """Roll ``s``'s sensor unit and the dataset's calibration: the dataset's unit
    (:meth:`AugmentConfig.sensor`; with params, the strip at the roll's drawn values) varied by
    the config's per-roll knobs from the roll's sensor-unit stream."""
    base, calibration = cfg.sensor()
    if s.strip is not None:
        base = cfg.params.array(s.strip)
    array = base.varied(np.random.default_rng(s.sensor_seed), cfg.taxel_gain_spread,
                        cfg.taxel_offset_sd_pa, cfg.hole_offset_tolerance_m,
                        noise_pa=s.values["noise_pa"])
    return array, calibration
