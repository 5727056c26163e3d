"""The layers and the engine boundary, checked on the source (every import, top-level or inside a
function) and, for the run-time rules, in a fresh process.

    common/                      leaf: imports nothing of the project
    urdf/spec.py                 the documented dimensions (urdf/build.py: the generator)
    twin/                        simulation, controllers, procedure, sensor model
    augment/                     datasets of rolls            (uses twin)
    learn/                       features and models          (uses twin's filter, augment's reader)
    real/                        hardware                     (uses twin's interfaces)
    etroll/                      the command line on top      (uses every package)
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "etroll", "twin", "urdf", "augment", "learn", "real", "twinmode")
ENGINE = {"twin/world.py", "twin/render.py"}
ENGINE_FREE = {"twin/controllers.py", "twin/procedure.py", "twin/sensor.py", "twin/taxels.py",
               "twin/gripper.py", "twin/geometry.py", "twin/seeds.py", "twin/params.py",
               "twinmode/observer.py",
               "twinmode/trace_metrics.py",
               # the calibration's sensor fit; its contact.py mirrors the sessions again
               *(f"twinmode/calibrate/{name}.py" for name in ("sessions", "model", "fit",
                                                              "result")),
               *(f"twin/sensorfit/{p.name}" for p in (ROOT / "twin" / "sensorfit").glob("*.py"))}
#: package -> project packages it must never import
FORBIDDEN = {
    "common": set(PACKAGES) - {"common"},
    "urdf": {"etroll", "twin", "augment", "learn", "real", "twinmode"},
    "twin": {"etroll", "augment", "learn", "real", "twinmode"},
    "augment": {"etroll", "learn", "real", "twinmode"},
    "learn": {"etroll", "real", "twinmode"},
    "real": {"etroll", "augment", "learn", "twinmode"},
    "twinmode": {"etroll", "augment"},
}
#: Twin mode's modules that may reach the hardware layer: the live loop, and the commands
#: that wire it; the rest of twin mode (mirror, observer, session, compare, calibrate, ...)
#: knows the simulation and the session format, never the serial port.
TWINMODE_ABOVE_REAL = {"twinmode/live.py", "twinmode/commands.py"}


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def modules(pkg: str):
    for path in sorted((ROOT / pkg).rglob("*.py")):
        yield path.relative_to(ROOT).as_posix(), imports(path)


def test_only_the_simulation_layer_imports_pybullet():
    offenders = [rel for pkg in PACKAGES for rel, names in modules(pkg)
                 if any(n.split(".")[0] == "pybullet" for n in names) and rel not in ENGINE]
    assert offenders == []


def test_only_real_talks_to_hardware_libraries():
    offenders = [rel for pkg in PACKAGES if pkg != "real" for rel, names in modules(pkg)
                 if {n.split(".")[0] for n in names} & {"dynamixel_sdk", "serial"}]
    assert offenders == []


def test_engine_free_modules_do_not_reach_the_world():
    for rel in ENGINE_FREE:
        names = imports(ROOT / rel)
        assert not names & {"pybullet", "twin.world", "twin.render", "twin.roll"}, rel


@pytest.mark.parametrize("pkg", sorted(FORBIDDEN))
def test_layers(pkg):
    offenders = [(rel, n) for rel, names in modules(pkg) for n in names
                 if n.split(".")[0] in FORBIDDEN[pkg]]
    assert offenders == []


def test_only_twin_modes_live_loop_reaches_the_hardware():
    offenders = [rel for rel, names in modules("twinmode")
                 if any(n.split(".")[0] == "real" for n in names)
                 and rel not in TWINMODE_ABOVE_REAL]
    assert offenders == []


def test_only_the_urdf_package_reaches_the_generator():
    offenders = [rel for pkg in PACKAGES if pkg != "urdf" for rel, names in modules(pkg)
                 if "urdf.build" in names or "trimesh" in {n.split(".")[0] for n in names}]
    assert offenders == []


def test_a_built_in_roll_imports_neither_the_generator_nor_trimesh():
    code = ("import sys; from twin.roll import RollConfig, run_roll; "
            "from twin.procedure import PALM_STUDY; "
            "run_roll(RollConfig('hexagon'), PALM_STUDY); "
            "print(sorted(m for m in ('urdf.build', 'trimesh') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert res.stdout.strip().splitlines()[-1] == "[]"
