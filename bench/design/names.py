"""The names of the shipped laws, importable without the design tools.

Every command's parser offers them (``--law``); taking them from here keeps
``hilbench --help`` and each orchestrated child from loading python-control,
scipy and matplotlib just to list choices.
"""

from __future__ import annotations

#: The shipped closed-loop laws (:func:`bench.design.catalog.build`).
LAWS = ("ppi", "2dof-ppi", "ppi-afb", "hinf", "hinf-afb")
#: Open-loop excitations for identification (no controller file).
EXCITATIONS = ("chirp",)
