"""hilbench: everything around the emulated drive (controller, design, bus, telemetry, CLI).

A process that :func:`bench.lifeline.child_env` started ties itself to its
parent here, on the first import of ``bench``: before the heavy imports
(numpy, python-control, Zenoh) that can take seconds on a loaded machine,
during which a parent that dies would otherwise leave it behind.
"""

from bench import lifeline as _lifeline

_lifeline.tie_to_parent()
