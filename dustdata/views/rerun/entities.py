"""Entity paths and timelines of the QA recording (the layout ``docs/qa.md`` documents).

Every dustdata recording is a subtree ``/<recording>``: ``world`` holds the 3D scene (the
sensor's transform per frame, its points, the reference model, the trajectory),
``range_image`` the ring x column images, ``series`` one time series per quantity (and
``series/cue`` one per pre-labeling cue).
"""

from __future__ import annotations

from dataclasses import dataclass

#: Timeline of the dataset frame index (a sequence).
FRAME_TIMELINE = "frame"
#: Timeline of each frame's first measurement (a timestamp, or a duration since sensor power-up).
SENSOR_TIMELINE = "sensor_time"

#: Archetype names of the extra per-point components beside ``Points3D``.
POINT_EXTRAS = "DustdataPoint"
INTENSITY_COLOURING = "IntensityColouring"
REFLECTIVITY_COLOURING = "ReflectivityColouring"
#: Archetype name of the deciding cue's class id per point (stores with ``prelabel_cue``).
PRELABEL_CUE = "PrelabelCue"
#: Component names (archetype:field) that a 3D view can map onto ``Points3D:colors``.
INTENSITY_COLORS = f"{INTENSITY_COLOURING}:colors"
REFLECTIVITY_COLORS = f"{REFLECTIVITY_COLOURING}:colors"
#: Component name that a 3D view maps onto ``Points3D:class_ids`` to show the points by cue.
CUE_CLASS_IDS = f"{PRELABEL_CUE}:class_ids"
#: The series folder of the points each cue decided, one series per cue (``series/cue/<cue>``).
CUE_SERIES = "cue"

#: Time series of every recording, in the order the layout shows them: (entity name, view title, legend).
SERIES: tuple[tuple[str, str, str], ...] = (
    ("dust_share", "dust share", "dust points / points"),
    ("points", "points", "points per frame"),
    ("prelabel_score_mean", "pre-label score", "mean pre-label score"),
    ("disagreement", "manual overrides", "points whose manual label overrides the pre-label"),
)


@dataclass(frozen=True, slots=True)
class RecordingEntities:
    """The entity paths of one dustdata recording."""

    recording: str

    @property
    def root(self) -> str:
        """The recording's subtree."""
        return f"/{self.recording}"

    @property
    def world(self) -> str:
        """The 3D scene, world coordinates (right-handed, z up)."""
        return f"{self.root}/world"

    @property
    def sensor(self) -> str:
        """The sensor: its pose per frame as a transform."""
        return f"{self.world}/sensor"

    @property
    def points(self) -> str:
        """The frame's points, sensor coordinates."""
        return f"{self.sensor}/points"

    @property
    def static_reference(self) -> str:
        """A static sensor's reference surface, sensor coordinates."""
        return f"{self.sensor}/reference"

    @property
    def reference_map(self) -> str:
        """A moving sensor's reference map, world coordinates."""
        return f"{self.world}/reference_map"

    @property
    def trajectory(self) -> str:
        """A moving sensor's path, world coordinates."""
        return f"{self.world}/trajectory"

    @property
    def range_images(self) -> str:
        """The ring x column images."""
        return f"{self.root}/range_image"

    @property
    def label_image(self) -> str:
        """Class per pixel (first return)."""
        return f"{self.range_images}/label"

    @property
    def range_image(self) -> str:
        """Range per pixel (first return), centimetres."""
        return f"{self.range_images}/range"

    @property
    def cue_image(self) -> str:
        """Deciding cue per pixel (first return), as cue class ids."""
        return f"{self.range_images}/cue"

    @property
    def reference_image(self) -> str:
        """A static sensor's reference surface range per pixel, centimetres."""
        return f"{self.range_images}/reference"

    def series(self, name: str) -> str:
        """One time series."""
        return f"{self.root}/series/{name}"
