"""The application layer: the ``etroll`` command, on top of twin/, augment/, learn/ and real/.

Each package registers its own commands (``<package>.commands.register``); this package only
assembles them and runs the one that was asked for.
"""

from common import __version__

__all__ = ["__version__"]
