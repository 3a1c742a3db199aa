"""Pre-labeling: dust is what a dust-free reference of the same place does not explain.

- :mod:`~dustdata.steps.prelabel.params`: parameters, cue codes, the label encoding;
- :mod:`~dustdata.steps.prelabel.static`: the static sensor's reference range image;
- :mod:`~dustdata.steps.prelabel.static_cues`: second return, spatial coherence;
- :mod:`~dustdata.steps.prelabel.static_sweeps`: persistence and steadiness across sweeps;
- :mod:`~dustdata.steps.prelabel.static_attached`: lone returns attached to a solid object;
- :mod:`~dustdata.steps.prelabel.moving`: the moving sensor's reference map in the world frame;
- :mod:`~dustdata.steps.prelabel.moving_cues`: local surface model, second return, solid and continued objects.

Only :mod:`~dustdata.steps.prelabel.params` is imported with the package: the config reads it
in every command, while the labelers (and scipy, which they need) are loaded when first named
here, so a process that never labels does not pay their imports.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from dustdata.steps.prelabel.params import Cue, PrelabelMethod, PrelabelParams, SubsetKind

if TYPE_CHECKING:
    from dustdata.steps.prelabel.moving import MovingReference, prelabel_moving, to_world
    from dustdata.steps.prelabel.moving_cues import LocalSurfaces, SolidObjects
    from dustdata.steps.prelabel.static import StaticLabeler, StaticReference, prelabel_static
    from dustdata.steps.prelabel.static_cues import solid_foreground, veiling_at
    from dustdata.steps.prelabel.static_sweeps import SolidImage, persisting_at
    from dustdata.steps.prelabel.voxels import voxel_keys

#: Where each name loaded on first use lives (a submodule of this package).
_LAZY = {
    "MovingReference": "moving",
    "prelabel_moving": "moving",
    "to_world": "moving",
    "LocalSurfaces": "moving_cues",
    "SolidObjects": "moving_cues",
    "StaticLabeler": "static",
    "StaticReference": "static",
    "prelabel_static": "static",
    "solid_foreground": "static_cues",
    "veiling_at": "static_cues",
    "SolidImage": "static_sweeps",
    "persisting_at": "static_sweeps",
    "voxel_keys": "voxels",
}


def __getattr__(name: str) -> object:
    """Load a labeler's name from its submodule the first time it is asked for."""
    home = _LAZY.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{home}"), name)


__all__ = [
    "Cue",
    "LocalSurfaces",
    "MovingReference",
    "PrelabelMethod",
    "PrelabelParams",
    "SolidImage",
    "SolidObjects",
    "StaticLabeler",
    "StaticReference",
    "SubsetKind",
    "persisting_at",
    "prelabel_moving",
    "prelabel_static",
    "solid_foreground",
    "to_world",
    "veiling_at",
    "voxel_keys",
]
