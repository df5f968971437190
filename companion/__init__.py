"""Companion computer software for an unmanned aerial manipulator (UAM).

`companion.control` is the pure control core (no I/O, no clock); the rest of the package is the
shell around it: command line, paper reproduction, benchmarks and, later, the MAVLink app.
"""

__version__ = "0.1.0"
