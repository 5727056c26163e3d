"""The engine boundary: only the simulation layer (twin/world.py, twin/render.py) imports
pybullet; the controllers, procedure and sensor model import neither pybullet nor the world."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("twin", "urdf", "augment", "learn", "real")
ENGINE = {"twin/world.py", "twin/render.py"}
ENGINE_FREE = {"twin/controllers.py", "twin/procedure.py", "twin/sensor.py", "twin/taxels.py",
               "twin/gripper.py", "twin/geometry.py"}


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_only_the_simulation_layer_imports_pybullet():
    offenders = []
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            if any(n.split(".")[0] == "pybullet" for n in imports(path)) and rel not in ENGINE:
                offenders.append(rel)
    assert offenders == []


def test_engine_free_modules_do_not_reach_the_world():
    for rel in ENGINE_FREE:
        names = imports(ROOT / rel)
        assert not names & {"pybullet", "twin.world", "twin.render", "twin.roll"}, rel
