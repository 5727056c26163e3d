"""Leaf helpers shared by every layer (twin, augment, learn, real, etroll): output files that are
checked before the work and written atomically, and the command-line conventions. This package
imports nothing else of the project."""

__version__ = "0.1.0"
