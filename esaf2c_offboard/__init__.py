"""ESAF2C offboard: interval type-2 fuzzy sliding-mode position control over MAVLink.

Frames: MAVLink local NED (x north, y east, z down, metres); altitude is ``-z``.
"""

__version__ = "0.1.0"
