"""The blueprint the viewer opens on: per recording a tab, the 3D scene beside images and series.

The 3D scene has three tabs over the same points: by class (the annotation context), by
intensity and by reflectivity. The last two map an extra colour component of the points onto
``Points3D:colors`` (a Rerun component mapping), so the positions are stored once.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.encodings import ComponentSourceKind, VisualizerComponentMapping

from dustdata.views.rerun.entities import (
    FRAME_TIMELINE,
    INTENSITY_COLORS,
    REFLECTIVITY_COLORS,
    SERIES,
    RecordingEntities,
)

if TYPE_CHECKING:
    from dustdata.views.rerun.selection import RecordingSelection, Selection


def _scene(entities: RecordingEntities, name: str, colors: str | None) -> rrb.Spatial3DView:
    """A 3D view of the recording's world; ``colors`` names the component that colours the points."""
    if colors is None:
        return rrb.Spatial3DView(origin=entities.world, name=name)
    mapping = VisualizerComponentMapping(
        "Points3D:colors", ComponentSourceKind.SourceComponent, source_component=colors
    )
    visualizer = rr.Points3D.from_fields().visualizer(mappings=[mapping])
    return rrb.Spatial3DView(origin=entities.world, name=name, overrides={entities.points: visualizer})


def recording_layout(recording: RecordingSelection) -> rrb.Horizontal:
    """The 3D scene (two thirds of the width) beside the range images over the time series."""
    entities = RecordingEntities(recording.name)
    scene = rrb.Tabs(
        _scene(entities, "by class", None),
        _scene(entities, "by intensity", INTENSITY_COLORS),
        _scene(entities, "by reflectivity", REFLECTIVITY_COLORS),
        active_tab=0,
    )
    images = [
        rrb.Spatial2DView(origin=entities.label_image, name="class (range image)"),
        rrb.Spatial2DView(origin=entities.range_image, name="range (cm)"),
    ]
    if recording.kind == "static":
        images.append(rrb.Spatial2DView(origin=entities.reference_image, name="reference surface (cm)"))
    series = [rrb.TimeSeriesView(origin=entities.series(name), name=title) for name, title, _ in SERIES]
    side = rrb.Vertical(rrb.Vertical(*images), rrb.Grid(*series, grid_columns=2), row_shares=[1, 1])
    return rrb.Horizontal(scene, side, column_shares=[2, 1], name=recording.name)


def blueprint(selection: Selection) -> rrb.Blueprint:
    """One tab per recording (the first open), on the frame timeline."""
    layouts = [recording_layout(recording) for recording in selection.recordings]
    return rrb.Blueprint(
        rrb.Tabs(*layouts, active_tab=0),
        rrb.TimePanel(timeline=FRAME_TIMELINE),
        collapse_panels=False,
    )
