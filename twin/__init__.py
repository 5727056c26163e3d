"""E-TRoll Twin: the simulated gripper (PyBullet), its controllers and rolling procedure, and the
barometric taxel model. Only :mod:`twin.world` and :mod:`twin.render` import pybullet."""

from common import __version__

__all__ = ["__version__"]
