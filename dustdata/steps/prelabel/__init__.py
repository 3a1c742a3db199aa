"""Pre-labeling: dust is what a dust-free reference of the same place does not explain.

- :mod:`~dustdata.steps.prelabel.params`: parameters, cue codes, the label encoding;
- :mod:`~dustdata.steps.prelabel.static`: the static sensor's reference range image;
- :mod:`~dustdata.steps.prelabel.static_cues`: second return, spatial coherence;
- :mod:`~dustdata.steps.prelabel.static_sweeps`: persistence and steadiness across sweeps;
- :mod:`~dustdata.steps.prelabel.static_attached`: lone returns attached to a solid object;
- :mod:`~dustdata.steps.prelabel.moving`: the moving sensor's reference map in the world frame;
- :mod:`~dustdata.steps.prelabel.moving_cues`: local surface model, second return, solid and continued objects.
"""

from __future__ import annotations

from dustdata.steps.prelabel.moving import MovingReference, prelabel_moving, to_world
from dustdata.steps.prelabel.moving_cues import LocalSurfaces, SolidObjects
from dustdata.steps.prelabel.params import Cue, PrelabelMethod, PrelabelParams, SubsetKind
from dustdata.steps.prelabel.static import StaticLabeler, StaticReference, prelabel_static
from dustdata.steps.prelabel.static_cues import solid_foreground, veiling_returns
from dustdata.steps.prelabel.static_sweeps import SolidImage, persisting_at
from dustdata.steps.prelabel.voxels import voxel_keys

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
    "veiling_returns",
    "voxel_keys",
]
