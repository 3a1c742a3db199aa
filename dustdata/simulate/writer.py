"""``dustdata simulate``: write a preset's raw recordings, ground truth and ``dataset.toml``.

Layout of OUT::

    raw/        PCAP + metadata JSON per static recording, a ROS bag per moving one
    truth/      <name>.parquet per recording, <name>_trajectory.parquet when it moves
    dataset.toml          the config that builds the dataset
    simulation.json       what was simulated: per recording sweeps, returns, dust share
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.dataset.truth import TruthWriter, write_trajectory
from dustdata.errors import DustdataError
from dustdata.files import atomic_path, claim_folder
from dustdata.formats.ouster.profiles import LIDAR_MODES
from dustdata.simulate.presets import get_preset
from dustdata.simulate.raw import (
    ODOMETRY_TOPIC,
    POINTS_TOPIC,
    SECOND_TOPIC,
    write_bag_recording,
    write_pcap_recording,
)
from dustdata.simulate.recording import FIRST_SWEEP_S, plan_recording

if TYPE_CHECKING:
    from collections.abc import Callable

    from dustdata.simulate.presets import Preset, RecordingSpec
    from dustdata.simulate.recording import RecordingPlan
    from dustdata.simulate.sweep import Sweep

DATASET_TOML = "dataset.toml"
SUMMARY_JSON = "simulation.json"
#: Trajectory truth rate (Hz).
TRAJECTORY_HZ = 100


@dataclass(frozen=True)
class RecordingReport:
    """What one simulated recording holds."""

    name: str
    subset: str
    path: str
    sweeps: int
    returns: int
    dust: int
    seconds: float
    clean: bool

    @property
    def dust_share(self) -> float:
        """Share of returns that are dust."""
        return self.dust / self.returns if self.returns else 0.0


@dataclass
class SimulationReport:
    """What ``simulate`` wrote."""

    out: Path
    preset: str
    seed: int
    scale: float
    recordings: list[RecordingReport] = field(default_factory=list)

    def subsets(self) -> dict[str, dict[str, float]]:
        """Per subset (dusty recordings only): recordings, sweeps, returns and dust share."""
        table: dict[str, dict[str, float]] = {}
        for report in self.recordings:
            if report.clean:
                continue
            row = table.setdefault(report.subset, {"recordings": 0, "sweeps": 0, "returns": 0, "dust": 0})
            row["recordings"] += 1
            row["sweeps"] += report.sweeps
            row["returns"] += report.returns
            row["dust"] += report.dust
        for row in table.values():
            row["dust_share"] = row["dust"] / row["returns"] if row["returns"] else 0.0
        return table

    def describe(self) -> str:
        """Human summary, one line per subset."""
        lines = [f"simulated {self.preset} (seed {self.seed}, scale {self.scale:g}) into {self.out}"]
        for name, row in self.subsets().items():
            lines.append(
                f"  {name:12s} {int(row['recordings']):3d} recordings {int(row['sweeps']):6d} sweeps "
                f"{int(row['returns']):11,d} returns  dust {row['dust_share']:6.2%}"
            )
        lines.append(f"  config: {self.out / DATASET_TOML}")
        return "\n".join(lines)


def _raw_paths(spec: RecordingSpec) -> tuple[str, str | None]:
    """Raw recording path and metadata path, relative to OUT."""
    stem = spec.file_stem
    if spec.raw_format == "pcap":
        return f"raw/{stem}.pcap", f"raw/{stem}.json"
    if spec.raw_format == "rosbag1":
        return f"raw/{stem}.bag", None
    return f"raw/{stem}", None


def _simulate_one(out: Path, plan: RecordingPlan) -> RecordingReport:
    spec = plan.spec
    started = time.perf_counter()
    path, meta = _raw_paths(spec)
    # object ids as the ray tracer numbers them: the static boxes, then the movers (all absent from references)
    objects = [(box.name, False) for box in plan.scene.boxes] + [(mover.name, True) for mover in plan.scene.movers]
    with TruthWriter(out / "truth" / f"{spec.file_stem}.parquet", spec.name, objects) as truth:

        def add_truth(sweep: Sweep) -> None:
            truth.add(sweep.index, *sweep.returns(), target=sweep.targets())

        if spec.raw_format == "pcap":
            assert meta is not None
            write_pcap_recording(plan, out / path, out / meta, add_truth)
        else:
            write_bag_recording(plan, out / path, add_truth)
    if plan.motion is not None:
        times = np.arange(0.0, FIRST_SWEEP_S + spec.duration_s + 0.3, 1.0 / TRAJECTORY_HZ)
        path_truth = out / "truth" / f"{spec.file_stem}_trajectory.parquet"
        poses = plan.motion.trajectory(plan.clock_ns(times), origin=spec.name, parent_frame="world", t_s=times)
        write_trajectory(path_truth, poses)
    return RecordingReport(
        name=spec.name,
        subset=spec.subset,
        path=path,
        sweeps=plan.sweeps,
        returns=truth.rows,
        dust=truth.dust,
        seconds=time.perf_counter() - started,
        clean=spec.clean,
    )


def simulate(
    out: Path,
    *,
    preset: str = "uchile-mini",
    seed: int = 0,
    scale: float = 1.0,
    data_dir: Path | None = None,
    progress: Callable[[RecordingReport], None] | None = None,
) -> SimulationReport:
    """Simulate every recording of ``preset`` into ``out`` and write its dataset config."""
    chosen = get_preset(preset)
    if scale != 1.0:
        chosen = chosen.scaled(scale)
    out = Path(out)
    claim_folder(out, "simulate")
    _check_same_simulation(out, preset, seed, scale)
    (out / "raw").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(exist_ok=True)
    report = SimulationReport(out=out, preset=preset, seed=seed, scale=scale)
    for spec in chosen.recordings:
        plan = plan_recording(spec, chosen.subset(spec.subset), seed, data_dir=data_dir)
        recording = _simulate_one(out, plan)
        report.recordings.append(recording)
        if progress is not None:
            progress(recording)
    with atomic_path(out / DATASET_TOML) as tmp:
        tmp.write_text(dataset_toml(chosen, seed, scale), encoding="utf-8")
    summary: dict[str, Any] = {
        "preset": preset,
        "seed": seed,
        "scale": scale,
        "recordings": [asdict(recording) | {"dust_share": recording.dust_share} for recording in report.recordings],
        "subsets": report.subsets(),
    }
    for entry in summary["recordings"]:
        del entry["seconds"]  # timings differ between runs; the summary must not
    with atomic_path(out / SUMMARY_JSON) as tmp:
        tmp.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return report


def _check_same_simulation(out: Path, preset: str, seed: int, scale: float) -> None:
    """Updating a simulation folder is re-running the same simulation; another one would mix recordings."""
    try:
        earlier = json.loads((out / SUMMARY_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    asked = {"preset": preset, "seed": seed, "scale": scale}
    held = {key: earlier.get(key) for key in asked}
    if held != asked:
        described = ", ".join(f"{key} {value}" for key, value in held.items())
        raise DustdataError(f"{out}: holds another simulation ({described}); give another folder")


def _toml_string(value: str) -> str:
    """A TOML basic string (JSON escaping is valid TOML for the characters used here)."""
    return json.dumps(value)


def _inline(table: dict[str, str]) -> str:
    return "{ " + ", ".join(f"{key} = {_toml_string(value)}" for key, value in table.items()) + " }"


#: Fewer dusty recordings than this in a subset and whole recordings cannot reach a split target.
_RECORDINGS_FOR_RECORDING_SPLITS = 6


def _splits_table(preset: Preset) -> list[str]:
    """``[splits]`` for a preset whose subsets hold only a few short recordings: one-second blocks."""
    dusty = [
        sum(1 for spec in preset.recordings if spec.subset == subset.name and not spec.clean)
        for subset in preset.subsets
    ]
    if min(dusty, default=0) >= _RECORDINGS_FOR_RECORDING_SPLITS:
        return []
    return [
        "",
        "# A few short recordings a subset: blocks of 1 s, with 0.2 s dropped between blocks that go to",
        "# different splits, get each split close to its target share (whole recordings could not).",
        "[splits]",
        'granularity = "segment"',
        "segment_s = 1.0",
        "guard_s = 0.2",
    ]


def dataset_toml(preset: Preset, seed: int, scale: float) -> str:
    """The dataset config that builds the simulated recordings (paths relative to OUT)."""
    lines = [
        f"# Written by `dustdata simulate --preset {preset.name} --seed {seed}"
        + (f" --scale {scale:g}`" if scale != 1.0 else "`"),
        "[dataset]",
        'name = "UCHILE-Dust-sim"',
        'version = "1.0.0"',
        'license = "CC-BY-4.0"',
        _kv("description", f"simulated {preset.name}, seed {seed}: raw recordings with ground truth"),
        "",
        "[defaults]",
        "min_range_m = 0.3",
        "max_range_m = 50.0",
        'echoes = "merge"',
        *_splits_table(preset),
    ]
    for subset in preset.subsets:
        lines += [
            "",
            "[[subsets]]",
            _kv("name", subset.name),
            _kv("kind", subset.kind),
            f"split = [{', '.join(str(part) for part in subset.split)}]",
        ]
    specs = {spec.name: spec for spec in preset.recordings}
    for spec in preset.recordings:
        if spec.clean:
            continue
        path, meta = _raw_paths(spec)
        lines += ["", "[[recordings]]", _kv("subset", spec.subset), _kv("name", spec.name), _kv("path", path)]
        if meta is not None:
            lines.append(_kv("meta", meta))
        if spec.raw_format != "pcap":
            lines += [_kv("points_topic", POINTS_TOPIC)]
            if spec.sensor.profile.endswith("_DUAL"):
                lines.append(_kv("second_return_topic", SECOND_TOPIC))
            lines.append(_kv("odometry_topic", ODOMETRY_TOPIC))
        if spec.reference is None:
            lead_in = int(np.ceil(spec.lead_in_s * LIDAR_MODES[spec.sensor.mode][1]))
            lines += [f"reference = {_inline({'frames': f'0:{lead_in}'})}", _kv("frames", f"{lead_in}:")]
        else:
            clean_path, clean_meta = _raw_paths(specs[spec.reference])
            reference = {"path": clean_path} | ({"meta": clean_meta} if clean_meta else {})
            lines.append(f"reference = {_inline(reference)}")
        lines.append(_kv("truth", f"truth/{spec.file_stem}.parquet"))
    return "\n".join(lines) + "\n"


def _kv(key: str, value: str) -> str:
    return f"{key} = {_toml_string(value)}"
