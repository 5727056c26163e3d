"""The one set of documented dimensions that every E-TRoll description is generated from.

Units are SI (m, kg, N, N m, rad, s) unless a name says otherwise. Each constant says where it
comes from:

* ``paper``: Zhou & Spiers, "E-TRoll: Tactile Sensing and Classification via A Simple Robotic
  Gripper for Extended Rolling Manipulations" (the seed paper), section and figure given.
* ``datasheet``: the ROBOTIS XM430-W350-R e-manual, or a part's vendor sheet.
* ``assumption``: our choice where the paper is silent, with the reasoning.

Frames (shared by the URDF, the simulation and the hardware layer):

* World/base frame: x along the palm (from the sensing finger towards the rubber finger),
  z along the fingers when they are perpendicular to the palm (fingers point up, gravity -z),
  y along the prism axis (the finger joints' rotation axis).
* Finger angle ``theta`` is the paper's angle between finger and palm: pi/2 when perpendicular,
  measured from +x counter-clockwise as seen from -y. The URDF joint angle is
  ``q = pi/2 - theta`` (revolute about +y: positive q tips the finger towards +x).
* Strip frame of the taxel array: origin on the rubber surface at the array midpoint (between
  taxels 6 and 7), ``along`` from finger base to tip, ``across`` along +y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Density of PLA, kg/m^3 (datasheet: NatureWorks Ingeo / typical filament sheets, 1.24 g/cm^3).
PLA_DENSITY = 1240.0


@dataclass(frozen=True)
class ServoSpec:
    """Dynamixel XM430-W350-R at 12 V (datasheet, ROBOTIS e-manual)."""

    model_number: int = 1020  # datasheet
    stall_torque_nm: float = 4.1  # datasheet: 4.1 N m @ 12 V, 2.3 A
    stall_current_a: float = 2.3  # datasheet
    no_load_speed_rad_s: float = 46.0 * 2.0 * math.pi / 60.0  # datasheet: 46 rpm @ 12 V
    gear_ratio: float = 353.5  # datasheet
    position_unit_rad: float = 2.0 * math.pi / 4096.0  # datasheet: 0.088 deg/unit, 4096/rev
    current_unit_a: float = 2.69e-3  # datasheet: 2.69 mA/unit
    velocity_unit_rad_s: float = 0.229 * 2.0 * math.pi / 60.0  # datasheet: 0.229 rpm/unit
    current_limit_units: int = 1193  # datasheet default Current Limit (~3.2 A)

    @property
    def torque_constant_nm_per_a(self) -> float:
        """Torque per ampere, N m/A, from the stall point (datasheet ratio; the real curve is
        not linear at low current, where gearbox friction dominates: an assumption)."""
        return self.stall_torque_nm / self.stall_current_a


@dataclass(frozen=True)
class TaxelLayout:
    """Where the twelve barometers of two TakkStrip 2 arrays sit along the sensing finger.

    The TakkStrip 2 documentation is no longer published (paper II-A: "no longer supported or
    manufactured"). Assumption: a 7.5 mm pitch within and across the two strips, which fits
    twelve taxels plus margins on the 132 mm finger with the array midpoint at l_mid = 85 mm
    (paper eq. 5), and puts the middle ten taxels (2-11) under the +-33 mm the contact travels
    during a parallel-palm roll (measured, docs/sources.md).
    """

    n_per_strip: int = 6  # paper II-A: six barometers per TakkStrip 2
    n_strips: int = 2  # paper II-A
    pitch_m: float = 7.5e-3  # assumption, see above
    midpoint_along_finger_m: float = 0.085  # paper eq. (5): l_mid = 85 mm
    package_length_m: float = 2.5e-3  # datasheet: Bosch BMP280 LGA 2.0 x 2.5 mm (long axis along)
    # Hole (vent) offset from the package centre along the strip, m. Datasheet drawing of the
    # BMP280 places the vent near one end of the lid; 0.6 mm is our reading of it (assumption).
    hole_offset_m: float = 0.6e-3
    # +1: hole towards the finger tip, -1: towards the base, per strip. Assumption: both strips
    # mounted the same way round, connectors towards the finger base.
    hole_direction: tuple[int, ...] = (+1, +1)
    used_channels: tuple[int, ...] = tuple(range(1, 11))  # paper III-C: middle ten of twelve
    # (0-based indices 1..10, i.e. taxels 2-11; taxel 1 at the finger base was faulty)
    sample_rate_hz: float = 45.0  # paper III-C: the barometers were collected at 45 Hz

    @property
    def n_taxels(self) -> int:
        return self.n_per_strip * self.n_strips

    def centers_along_strip(self) -> np.ndarray:
        """Package centres in the strip frame (m), taxel 1 nearest the finger base."""
        k = np.arange(self.n_taxels) - (self.n_taxels - 1) / 2.0
        return k * self.pitch_m

    def holes_along_strip(self) -> np.ndarray:
        """Hole positions in the strip frame (m)."""
        direction = np.repeat(np.asarray(self.hole_direction, dtype=float), self.n_per_strip)
        return self.centers_along_strip() + direction * self.hole_offset_m


@dataclass(frozen=True)
class GripperSpec:
    """Dimensions of the E-TRoll hand."""

    finger_length_m: float = 0.132  # paper II-A: two 1-DOF fingers of 132 mm
    palm_width_min_m: float = 0.050  # paper II-A: 50 mm between the finger joints
    palm_width_max_m: float = 0.150  # paper II-A: 150 mm
    # Distance from a finger's joint axis to its contact surface, m. Assumption chosen so that
    # the paper's fixed palm of 68.5 mm (Fig. 2) holds the 30 mm cylinder with both fingers
    # perpendicular: (68.5 - 30) / 2. The XM430 (28.5 x 46.5 mm) and its bracket sit between.
    surface_offset_m: float = 0.01925
    finger_width_m: float = 0.020  # across (y) width of the finger faces; assumption
    finger_plate_thickness_m: float = 0.004  # PLA plate behind the contact surface; assumption
    finger_plate_start_m: float = 0.010  # plate begins 10 mm above the joint axis; assumption
    strip_thickness_m: float = 0.003  # TakkStrip PCB + cast rubber; assumption
    strip_start_m: float = 0.040  # strip spans 40-130 mm along the finger; assumption
    strip_end_m: float = 0.130
    rubber_pad_thickness_m: float = 0.002  # mouse-pad rubber on the opposite finger; assumption
    finger_mass_kg: float = 0.030  # PLA plate + bracket, servo excluded (it sits on the carriage)
    carriage_mass_kg: float = 0.120  # XM430 (82 g, datasheet) + carriage and rail block
    base_size_m: tuple[float, float, float] = (0.20, 0.05, 0.02)  # palm housing; assumption
    palm_height_m: float = 0.0  # finger joint axes lie in the base frame's z = 0 plane
    # Rack and pinion (paper Fig. 3). Pinion pitch radius: assumption (module 1, 24 teeth).
    pinion_radius_m: float = 0.012
    # Surface friction coefficients (PyBullet multiplies the two surfaces'). Sources:
    # docs/sources.md measured rolling without slip at object 1.0 / rubber 1.5;
    # the cast rubber over the barometers is taken as 1.2 (assumption: a square prism slides
    # between parallel plates unless the product exceeds ~1 on both sides, same source).
    rubber_friction: float = 1.5
    strip_friction: float = 1.2
    spinning_friction: float = 0.002  # docs/sources.md: keeps the line contact from collapsing
    servo: ServoSpec = field(default_factory=ServoSpec)
    taxels: TaxelLayout = field(default_factory=TaxelLayout)

    @property
    def palm_force_limit_n(self) -> float:
        """Force on each rack at the palm servo's stall torque, N (datasheet / pinion radius)."""
        return self.servo.stall_torque_nm / self.pinion_radius_m

    @property
    def palm_speed_limit_m_s(self) -> float:
        """Speed of each rack at the servo's no-load speed, m/s."""
        return self.servo.no_load_speed_rad_s * self.pinion_radius_m


@dataclass(frozen=True)
class PrismSpec:
    """A right prism rolled by the hand: a regular polygon (or a circle) extruded along y.

    ``inscribed_diameter_m`` is the paper's "inner diameter" (III-A): the distance between two
    opposite faces of a polygon, or the diameter of the cylinder.
    """

    name: str
    sides: int  # 0 for a circular cylinder
    inscribed_diameter_m: float = 0.030  # paper III-A: 30 mm
    height_m: float = 0.050  # paper III-A: 50 mm
    infill: float = 0.25  # paper III-A: 25 % infill
    # Solid shell of the print: walls and top/bottom skins, m. Assumption: Raise3D slicer
    # defaults of 2 perimeters x 0.4 mm nozzle = 0.8 mm, 4 layers x 0.2 mm = 0.8 mm skins.
    shell_thickness_m: float = 0.0008
    density_kg_m3: float = PLA_DENSITY
    friction: float = 1.0  # PLA surface; docs/sources.md
    rgba: tuple[float, float, float, float] = (0.85, 0.55, 0.15, 1.0)
    vertex_angle_offset_rad: float = 0.0  # rotates the polygon about y in its own frame
    # A user-supplied convex cross-section instead of a regular polygon: (x, z) vertices in m,
    # counter-clockwise about the origin (its centroid is moved to the origin).
    vertices_m: tuple[tuple[float, float], ...] | None = None
    #: The outline's rotational symmetry (a square with rounded corners is still a square: 4,
    #: though its outline has 20 vertices); None: ``sides``.
    symmetry_sides: int | None = None
    #: The radius its corners were rounded by (:func:`rounded_prism`), m; 0: sharp.
    edge_radius_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"object name {self.name!r} must be a plain identifier")
        if self.vertices_m is not None:
            v = np.asarray(self.vertices_m, dtype=float)
            if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
                raise ValueError(f"{self.name}: vertices must be three or more (x, z) pairs")
            if not _is_convex_ccw(v):
                raise ValueError(f"{self.name}: vertices must form a convex polygon, "
                                 "counter-clockwise")
            object.__setattr__(self, "sides", len(v))
            apothem = _min_apothem(v - v.mean(axis=0))
            object.__setattr__(self, "inscribed_diameter_m", 2 * apothem)
        if self.sides not in (0,) and self.sides < 3:
            raise ValueError(f"{self.name}: a prism needs 0 (cylinder) or >= 3 sides")
        if not 0.005 <= self.inscribed_diameter_m <= 0.08:
            raise ValueError(f"{self.name}: inscribed diameter must be 5-80 mm")
        if not 0.01 <= self.height_m <= 0.2:
            raise ValueError(f"{self.name}: height must be 10-200 mm")
        if not 0.0 < self.infill <= 1.0:
            raise ValueError(f"{self.name}: infill must be in (0, 1]")
        if self.inscribed_diameter_m <= 2 * self.shell_thickness_m:
            raise ValueError(f"{self.name}: diameter must exceed twice the shell thickness")

    @property
    def is_cylinder(self) -> bool:
        return self.sides == 0

    @property
    def symmetry_rad(self) -> float:
        """The angle about its axis that maps the cross-section onto itself, rad (2 pi for a
        cylinder, whose angle nothing measures)."""
        n = self.symmetry_sides or self.sides
        return 2.0 * math.pi / n if n else 2.0 * math.pi

    @property
    def circumradius_m(self) -> float:
        r = self.inscribed_diameter_m / 2.0
        if self.is_cylinder:
            return r
        if self.vertices_m is not None:
            return float(np.linalg.norm(self.polygon_xz(), axis=1).max())
        return r / math.cos(math.pi / self.sides)

    def polygon_xz(self, inset_m: float = 0.0) -> np.ndarray:
        """Vertices (N, 2) of the cross-section in the object's x-z plane, counter-clockwise.

        The default orientation has a flat face towards -x (the sensing finger)."""
        if self.is_cylinder:
            raise ValueError("a cylinder has no polygon")
        if self.vertices_m is not None:
            v = np.asarray(self.vertices_m, dtype=float)
            v = v - v.mean(axis=0)
            if inset_m:
                v = _inset(v, inset_m)
            c, s = math.cos(self.vertex_angle_offset_rad), math.sin(self.vertex_angle_offset_rad)
            return v @ np.array([[c, s], [-s, c]])
        apothem = self.inscribed_diameter_m / 2.0 - inset_m
        r = apothem / math.cos(math.pi / self.sides)
        k = np.arange(self.sides)
        ang = math.pi + math.pi / self.sides + 2.0 * math.pi * k / self.sides
        ang = ang + self.vertex_angle_offset_rad
        return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)

    def width_along_x(self, angle_rad: float) -> float:
        """Extent of the cross-section along world x when rotated by ``angle_rad`` about y, m."""
        if self.is_cylinder:
            return self.inscribed_diameter_m
        v = self.polygon_xz()
        c, s = math.cos(angle_rad), math.sin(angle_rad)
        # rotation about +y maps (x, z) -> (c x + s z, -s x + c z)
        x = c * v[:, 0] + s * v[:, 1]
        return float(x.max() - x.min())


def _is_convex_ccw(v: np.ndarray) -> bool:
    d1 = np.roll(v, -1, axis=0) - v
    d2 = np.roll(d1, -1, axis=0)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return bool(np.all(cross > 0))


def _edge_lines(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals and offsets of a CCW polygon's edges (n . p <= d inside)."""
    d = np.roll(v, -1, axis=0) - v
    n = np.stack([d[:, 1], -d[:, 0]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, (n * v).sum(axis=1)


def _min_apothem(v: np.ndarray) -> float:
    n, d = _edge_lines(v)
    return float(d.min())


def _inset(v: np.ndarray, t: float) -> np.ndarray:
    """The polygon shrunk by t on every edge (vertices as intersections of offset edges)."""
    n, d = _edge_lines(v)
    d = d - t
    out = []
    for i in range(len(v)):
        a = np.stack([n[i - 1], n[i]])
        out.append(np.linalg.solve(a, np.array([d[i - 1], d[i]])))
    return np.asarray(out)


#: The paper's three objects (III-A), and further prisms for the open question of more classes.
OBJECTS: dict[str, PrismSpec] = {
    "cylinder": PrismSpec("cylinder", sides=0, rgba=(0.2, 0.5, 0.85, 1.0)),
    "hexagon": PrismSpec("hexagon", sides=6, rgba=(0.85, 0.55, 0.15, 1.0)),
    "square": PrismSpec("square", sides=4, rgba=(0.3, 0.7, 0.3, 1.0)),
}
EXTRA_OBJECTS: dict[str, PrismSpec] = {
    "triangle": PrismSpec("triangle", sides=3, rgba=(0.8, 0.3, 0.3, 1.0)),
    "pentagon": PrismSpec("pentagon", sides=5, rgba=(0.6, 0.3, 0.8, 1.0)),
}
ALL_OBJECTS: dict[str, PrismSpec] = {**OBJECTS, **EXTRA_OBJECTS}

DEFAULT_GRIPPER = GripperSpec()


def rounded_prism(obj: PrismSpec | str, radius_m: float) -> PrismSpec:
    """``obj`` with its edges rounded by ``radius_m`` (m, 0-5 mm): the polygon's corners replaced
    by arcs, the inset polygon grown back by the radius (shapely's buffer, four segments a
    quarter circle), as a worn or coarsely printed prism is. Its faces are the sharp prism's,
    its extent across the corners 2 r (1 / cos(pi / n) - 1) smaller (for a 30 mm square and
    1.5 mm: 1.2 mm). The cylinder, or a radius of 0, gives ``obj`` itself."""
    obj = resolve_object(obj)
    if not (isinstance(radius_m, int | float) and math.isfinite(radius_m)
            and 0 <= radius_m <= 0.005):
        raise ValueError(f"edge radius must be 0-5 mm, got {radius_m!r} m")
    if obj.is_cylinder or radius_m <= 0:
        return obj
    if obj.edge_radius_m > 0:
        raise ValueError(f"{obj.name} is already rounded")
    from shapely.geometry import Polygon

    outline = Polygon(obj.polygon_xz()).buffer(-radius_m).buffer(radius_m, quad_segs=4)
    v = np.asarray(outline.exterior.coords)[:-1]
    if Polygon(v).exterior.is_ccw is False:
        v = v[::-1]
    return PrismSpec(name=f"{obj.name}_r{int(round(radius_m * 1e5))}", sides=len(v),
                     inscribed_diameter_m=obj.inscribed_diameter_m, height_m=obj.height_m,
                     infill=obj.infill, shell_thickness_m=obj.shell_thickness_m,
                     density_kg_m3=obj.density_kg_m3, friction=obj.friction, rgba=obj.rgba,
                     vertices_m=tuple(map(tuple, v.tolist())),
                     symmetry_sides=obj.symmetry_sides or obj.sides, edge_radius_m=radius_m)


def resolve_object(obj: PrismSpec | str) -> PrismSpec:
    """A :class:`PrismSpec` by name (or itself); ``ValueError`` names the choices."""
    if isinstance(obj, PrismSpec):
        return obj
    try:
        return ALL_OBJECTS[obj]
    except KeyError:
        raise ValueError(f"unknown object {obj!r}; choose from {', '.join(ALL_OBJECTS)}") from None
