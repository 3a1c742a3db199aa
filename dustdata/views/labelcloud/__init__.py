"""labelCloud projects: export a build's frames for point-by-point correction, import the corrections.

Modules: ``project`` (layout, ``config.ini``, ``_classes.json``, manifest), ``clouds`` (point
cloud and segmentation files), ``sidecars`` (the identity of every exported point),
``frames`` (what is read from a build, review ranking), ``export``, ``imports`` and
``propagate`` (static sensors: one frame's corrections onto the same pixels of the others).
"""

from __future__ import annotations
