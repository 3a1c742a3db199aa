"""Presets: which recordings to simulate, shaped like UCHILE-Dust's five subsets.

``uchile-mini`` is small enough to simulate and build in about two minutes (one
recording a subset has the scene's confounders: people walking and standing,
dark and bright clothing, a cart, the lab's breaker hammer moving; in caren
parked dark objects); ``uchile-full-scale`` has the recordings, point clouds,
points per cloud and dust shares of each subset in the paper's Table 3 (58
recordings, 14,117 point clouds) for benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from dustdata.errors import DustdataError
from dustdata.formats.ouster.profiles import LIDAR_MODES

RawFormat = Literal["pcap", "rosbag1", "mcap", "sqlite3"]
SubsetKind = Literal["static", "moving"]

DUAL = "RNG19_RFL8_SIG16_NIR16_DUAL"
SINGLE = "RNG19_RFL8_SIG16_NIR16"


@dataclass(frozen=True)
class SensorSpec:
    """OS0 beams, lidar mode and UDP profile."""

    beams: int = 32
    mode: str = "512x10"
    profile: str = DUAL


@dataclass(frozen=True)
class SubsetSpec:
    """A subset: its scene, kind, split target and how much dust a release carries."""

    name: str
    kind: SubsetKind
    scene: str
    split: tuple[int, int, int]
    release_mass: float
    short: str


@dataclass(frozen=True)
class RecordingSpec:
    """One recording to simulate.

    ``reference`` names a clean recording of the same scene; without it the
    first ``lead_in_s`` seconds are the dust-free reference. ``clean``
    recordings have no dust and serve as references only. ``confounders``
    brings the scene's people and carts in after the lead-in (parked ones are
    there throughout); ``near_surface_dust`` adds releases next to a wall or
    the floor, whose dust comes within a few centimetres of the surface.
    ``second_dust_share`` above 0 lets dense plumes give a second dust return
    behind the first (``Conditions`` in ``simulate/sweep.py``); 0 keeps at most
    one dust return a beam.
    """

    name: str
    subset: str
    sensor: SensorSpec
    duration_s: float
    lead_in_s: float = 2.0
    releases: int = 2
    person: bool = False
    raw_format: RawFormat = "pcap"
    reference: str | None = None
    clean: bool = False
    confounders: bool = False
    near_surface_dust: bool = False
    release_mass: float | None = None  # None: the subset's; a preset's knob for its dust share
    second_dust_share: float = 0.0

    def __post_init__(self) -> None:
        """Refuse a share that is not one."""
        if not 0.0 <= self.second_dust_share <= 1.0:
            share = self.second_dust_share
            raise DustdataError(f"recording {self.name}: second_dust_share must be in [0, 1], got {share}")

    @property
    def built_sweeps(self) -> int:
        """Sweeps the build keeps: all but the lead-in's, or all when a clean recording is the reference."""
        rate = LIDAR_MODES[self.sensor.mode][1]
        sweeps = max(1, int(self.duration_s * rate))
        if self.clean:
            return 0
        if self.reference is not None:
            return sweeps
        return sweeps - min(sweeps, int(np.ceil(self.lead_in_s * rate)))

    @property
    def file_stem(self) -> str:
        """File name stem of the raw recording (``int1-r01`` -> ``int1_r01``)."""
        return self.name.replace("-", "_")


@dataclass(frozen=True)
class Preset:
    """A named set of subsets and recordings."""

    name: str
    subsets: tuple[SubsetSpec, ...]
    recordings: tuple[RecordingSpec, ...]

    def subset(self, name: str) -> SubsetSpec:
        """The subset called ``name``."""
        for subset in self.subsets:
            if subset.name == name:
                return subset
        raise KeyError(name)

    def recording(self, name: str) -> RecordingSpec:
        """The recording called ``name``."""
        for recording in self.recordings:
            if recording.name == name:
                return recording
        raise KeyError(name)

    def scaled(self, scale: float) -> Preset:
        """Every recording cut to ``scale`` of its length (lead-ins and references keep their share)."""
        if not 0 < scale <= 1:
            raise DustdataError(f"--scale must be in (0, 1], got {scale}")
        recordings = tuple(
            replace(
                recording,
                duration_s=max(recording.duration_s * scale, 1.0),
                lead_in_s=min(recording.lead_in_s, max(recording.duration_s * scale * 0.2, 0.3)),
                releases=max(1, round(recording.releases * scale)),
            )
            for recording in self.recordings
        )
        return replace(self, recordings=recordings)


SUBSETS = (
    SubsetSpec("interior-1", "static", "lab-room", (82, 9, 9), 18.0, "int1"),
    SubsetSpec("interior-2", "static", "lab-hall", (80, 10, 10), 36.0, "int2"),
    SubsetSpec("exterior-1", "static", "courtyard", (75, 10, 15), 60.0, "ext1"),
    SubsetSpec("exterior-2", "static", "open-yard", (75, 10, 15), 11.0, "ext2"),
    SubsetSpec("caren", "moving", "open-field", (70, 15, 15), 10.0, "caren"),
)


def _mini() -> Preset:
    wide = SensorSpec(32, "1024x10", DUAL)
    narrow = SensorSpec(32, "512x10", DUAL)
    single = SensorSpec(32, "512x10", SINGLE)
    dense = SensorSpec(128, "512x10", DUAL)
    recordings = (
        RecordingSpec("int1-r01", "interior-1", wide, 8.0, person=True),
        RecordingSpec("int1-r02", "interior-1", narrow, 8.0, confounders=True),
        RecordingSpec("int1-r03", "interior-1", single, 6.0, lead_in_s=0.5, reference="int1-clean"),
        RecordingSpec("int1-clean", "interior-1", single, 3.0, lead_in_s=3.0, releases=0, clean=True),
        RecordingSpec("int2-r01", "interior-2", dense, 5.0, releases=1, confounders=True),
        RecordingSpec("int2-r02", "interior-2", narrow, 8.0, person=True),
        RecordingSpec("ext1-r01", "exterior-1", narrow, 10.0, person=True, releases=3),
        RecordingSpec("ext1-r02", "exterior-1", wide, 6.0, lead_in_s=0.5, reference="ext1-clean", confounders=True),
        RecordingSpec("ext1-clean", "exterior-1", wide, 3.0, lead_in_s=3.0, releases=0, clean=True),
        RecordingSpec("ext2-r01", "exterior-2", narrow, 8.0, confounders=True),
        RecordingSpec("ext2-r02", "exterior-2", single, 6.0, person=True),
        RecordingSpec("caren-r01", "caren", narrow, 8.0, raw_format="rosbag1", reference="caren-clean"),
        RecordingSpec("caren-r02", "caren", narrow, 8.0, raw_format="mcap", reference="caren-clean", confounders=True),
        RecordingSpec("caren-r03", "caren", narrow, 6.0, raw_format="sqlite3", reference="caren-clean", releases=1),
        RecordingSpec("caren-clean", "caren", narrow, 8.0, lead_in_s=8.0, releases=0, raw_format="mcap", clean=True),
    )
    return Preset("uchile-mini", SUBSETS, recordings)


def _confounders() -> Preset:
    """Per subset one recording with people and carts, one with dust next to walls and floors."""
    sensor = SensorSpec(32, "512x10", DUAL)
    recordings: list[RecordingSpec] = []
    for subset in SUBSETS:
        moving = subset.kind == "moving"
        common = {"raw_format": "mcap" if moving else "pcap", "reference": f"{subset.short}-clean" if moving else None}
        recordings.append(RecordingSpec(f"{subset.short}-people", subset.name, sensor, 9.0, confounders=True, **common))  # type: ignore[arg-type]
        recordings.append(
            RecordingSpec(f"{subset.short}-walls", subset.name, sensor, 8.0, near_surface_dust=True, **common)  # type: ignore[arg-type]
        )
    recordings.append(
        RecordingSpec("caren-clean", "caren", sensor, 9.0, lead_in_s=9.0, releases=0, raw_format="mcap", clean=True)
    )
    return Preset("uchile-confounders", SUBSETS, tuple(recordings))


#: Recordings and point clouds (built sweeps) per subset of the full-scale preset: UCHILE-Dust's
#: Table 3, 58 recordings and 14,117 point clouds. Lead-ins and clean references come on top.
FULL_SCALE_SIZES = {
    "interior-1": (10, 1874),
    "interior-2": (12, 1740),
    "exterior-1": (10, 1529),
    "exterior-2": (13, 1885),
    "caren": (13, 7089),
}


@dataclass(frozen=True)
class FullScaleLook:
    """How a full-scale subset reaches Table 3's points per cloud and dust share.

    ``dense_share`` of the subset's point clouds come from OS0-32 2048x10
    recordings, the rest from 1024x10 ones: the mix lands the average number of
    points per cloud the build keeps near the paper's. ``release_mass`` and one
    release every ``release_every_s`` set the dust share.
    """

    dense_share: float
    release_mass: float
    release_every_s: float


#: Calibrated on full-length recordings, simulated and built (docs/simulate.md).
FULL_SCALE_LOOKS = {
    "interior-1": FullScaleLook(0.15, 4.5, 5.0),
    "interior-2": FullScaleLook(0.17, 20.0, 2.5),
    "exterior-1": FullScaleLook(0.20, 12.7, 5.0),
    "exterior-2": FullScaleLook(0.72, 6.4, 5.0),
    "caren": FullScaleLook(0.70, 4.8, 5.0),
}
_CAREN_FORMATS: tuple[RawFormat, ...] = ("rosbag1", "mcap", "sqlite3")
#: Lead-in of a full-scale static recording (s): its dust-free reference.
FULL_SCALE_LEAD_IN_S = 2.0
#: Shortest full-scale recording (s), lead-in included.
FULL_SCALE_SHORTEST_S = 15.0


def split_sweeps(total: int, count: int, minimum: int) -> list[int]:
    """``total`` sweeps over ``count`` recordings, each at least ``minimum``, of unequal lengths, summing exactly."""
    if count == 0:
        return []
    spare = total - count * minimum
    weights = [1.0 + (index * 7 % 5) * 0.25 for index in range(count)]
    ideal = [spare * weight / sum(weights) for weight in weights]
    sweeps = [int(value) for value in ideal]
    by_remainder = sorted(range(count), key=lambda index: (sweeps[index] - ideal[index], index))
    for index in by_remainder[: spare - sum(sweeps)]:
        sweeps[index] += 1
    return [minimum + value for value in sweeps]


def _full_scale_subset(subset: SubsetSpec) -> list[RecordingSpec]:
    """A subset's recordings: the dense-sensor ones first, lengths summing to Table 3's point clouds."""
    count, clouds = FULL_SCALE_SIZES[subset.name]
    look = FULL_SCALE_LOOKS[subset.name]
    dense_count = max(1, round(look.dense_share * count))
    dense_clouds = round(look.dense_share * clouds)
    sensors = [SensorSpec(32, "2048x10", DUAL)] * dense_count + [SensorSpec(32, "1024x10", DUAL)] * (
        count - dense_count
    )
    moving = subset.kind == "moving"
    lead_in_s = FULL_SCALE_LEAD_IN_S
    minimum = round((FULL_SCALE_SHORTEST_S - (0.0 if moving else lead_in_s)) * 10)
    built = split_sweeps(dense_clouds, dense_count, minimum) + split_sweeps(
        clouds - dense_clouds, count - dense_count, minimum
    )
    recordings = []
    for index, (sensor, sweeps) in enumerate(zip(sensors, built, strict=True)):
        duration = sweeps / 10.0 + (0.0 if moving else lead_in_s)
        recordings.append(
            RecordingSpec(
                f"{subset.short}-r{index + 1:02d}",
                subset.name,
                sensor,
                round(duration, 1),
                lead_in_s=lead_in_s,
                releases=max(1, round((duration - lead_in_s) / look.release_every_s)),
                person=index % 3 == 1,
                raw_format=_CAREN_FORMATS[index % 3] if moving else "pcap",
                reference=f"{subset.short}-clean" if moving else None,
                release_mass=look.release_mass,
            )
        )
    if moving:
        longest = max(recording.duration_s for recording in recordings)
        clean = SensorSpec(32, "2048x10", DUAL)
        recordings.append(
            RecordingSpec(
                f"{subset.short}-clean",
                subset.name,
                clean,
                longest,
                lead_in_s=longest,
                releases=0,
                raw_format="mcap",
                clean=True,
            )
        )
    return recordings


def _full_scale() -> Preset:
    recordings: list[RecordingSpec] = []
    for subset in SUBSETS:
        recordings += _full_scale_subset(subset)
    return Preset("uchile-full-scale", SUBSETS, tuple(recordings))


def _confounders_dense() -> Preset:
    """``uchile-confounders`` with dense plumes: a second dust return where the plume behind the first is deep."""
    base = _confounders()
    recordings = tuple(
        recording if recording.clean else replace(recording, second_dust_share=DENSE_SECOND_DUST_SHARE)
        for recording in base.recordings
    )
    return replace(base, name="uchile-confounders-dense", recordings=recordings)


#: ``second_dust_share`` of ``uchile-confounders-dense``: the depth left behind a first dust return echoes as it would
#: in front.
DENSE_SECOND_DUST_SHARE = 1.0

PRESETS = {
    "uchile-mini": _mini,
    "uchile-full-scale": _full_scale,
    "uchile-confounders": _confounders,
    "uchile-confounders-dense": _confounders_dense,
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``."""
    factory = PRESETS.get(name)
    if factory is None:
        raise DustdataError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
    return factory()
