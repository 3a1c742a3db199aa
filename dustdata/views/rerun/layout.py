"""The blueprint the viewer opens on: per recording a tab, the 3D scene beside images and series.

The 3D scene has three tabs over the same points: by class (the annotation context), by
intensity and by reflectivity; a fourth, by cue, where the store has ``prelabel_cue``. The
intensity and reflectivity tabs map an extra colour component of the points onto
``Points3D:colors``, the cue tab the cue class ids onto ``Points3D:class_ids`` (Rerun component
mappings), so the positions are stored once.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.encodings import ComponentSourceKind, VisualizerComponentMapping

from dustdata.views.rerun.entities import (
    CUE_CLASS_IDS,
    CUE_SERIES,
    FRAME_TIMELINE,
    INTENSITY_COLORS,
    REFLECTIVITY_COLORS,
    SERIES,
    RecordingEntities,
)

if TYPE_CHECKING:
    from dustdata.views.rerun.selection import RecordingSelection, Selection


def _scene(entities: RecordingEntities, name: str, target: str | None = None, source: str = "") -> rrb.Spatial3DView:
    """A 3D view of the recording's world; the points' component ``target`` read from ``source``."""
    if target is None:
        return rrb.Spatial3DView(origin=entities.world, name=name)
    mapping = VisualizerComponentMapping(target, ComponentSourceKind.SourceComponent, source_component=source)
    visualizer = rr.Points3D.from_fields().visualizer(mappings=[mapping])
    return rrb.Spatial3DView(origin=entities.world, name=name, overrides={entities.points: visualizer})


def recording_layout(recording: RecordingSelection) -> rrb.Horizontal:
    """The 3D scene (two thirds of the width) beside the range images over the time series."""
    entities = RecordingEntities(recording.name)
    scenes = [
        _scene(entities, "by class"),
        _scene(entities, "by intensity", "Points3D:colors", INTENSITY_COLORS),
        _scene(entities, "by reflectivity", "Points3D:colors", REFLECTIVITY_COLORS),
    ]
    images = [
        rrb.Spatial2DView(origin=entities.label_image, name="class (range image)"),
        rrb.Spatial2DView(origin=entities.range_image, name="range (cm)"),
    ]
    series = [rrb.TimeSeriesView(origin=entities.series(name), name=title) for name, title, _ in SERIES]
    if recording.has_cue:
        scenes.append(_scene(entities, "by cue", "Points3D:class_ids", CUE_CLASS_IDS))
        images.append(rrb.Spatial2DView(origin=entities.cue_image, name="deciding cue (range image)"))
        series.append(rrb.TimeSeriesView(origin=entities.series(CUE_SERIES), name="points per deciding cue"))
    if recording.kind == "static":
        images.append(rrb.Spatial2DView(origin=entities.reference_image, name="reference surface (cm)"))
    scene = rrb.Tabs(*scenes, active_tab=0)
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
