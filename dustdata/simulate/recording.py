"""One recording's plan (scene, sensor, dust, clocks, drive) and its sweeps, in time order.

Everything random in a recording comes from generators seeded by a stable
hash of (seed, recording name), so the same seed gives the same bytes; what
must match between a recording and its clean reference (glass ghosts, the
drive) is seeded by the scene instead.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from dustdata.poses import yaw_rotation
from dustdata.simulate.drive import Drive, PlanarMotion, drive_motion
from dustdata.simulate.dust import Puffs, Release, make_puffs, puffs_at
from dustdata.simulate.scenes import SCENES, Scene
from dustdata.simulate.sensor import SensorModel, make_sensor
from dustdata.simulate.sweep import Conditions, Sweep, rays_in_world, simulate_returns, static_view, to_sweep

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.simulate.presets import RecordingSpec, SubsetSpec
    from dustdata.simulate.scenes import Mover

#: Simulated time of the first sweep's start (s): odometry runs a little before the first sweep.
FIRST_SWEEP_S = 0.2
#: base_link -> os_sensor on the robot (m): ahead of the axle, on a mast.
BASE_TO_SENSOR = (0.15, 0.0, 0.75)
#: Walking speed of the person crossing the scene (m/s).
WALK_MPS = 1.3
#: Wall-clock start of the simulated campaign (ns since the epoch).
CAMPAIGN_START_NS = 1_696_150_800 * 1_000_000_000


def stable_seed(*parts: object) -> int:
    """A 64-bit seed from a stable hash of ``parts`` (never Python's randomized ``hash``)."""
    digest = hashlib.sha256("\x1f".join(str(part) for part in parts).encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "little")


@dataclass(frozen=True)
class RecordingPlan:
    """Everything needed to simulate one recording's sweeps."""

    spec: RecordingSpec
    subset: SubsetSpec
    scene: Scene
    sensor: SensorModel
    puffs: Puffs
    seed: int
    sweeps: int
    lead_in_sweeps: int
    first_frame_id: int
    clock_start_ns: int  # sensor clock (boot time for PCAPs, ROS time for bags) at the first sweep
    wall_start_ns: int  # wall clock at the first sweep
    clock_drift: float  # relative rate error of the sensor clock
    motion: PlanarMotion | None  # the robot's true drive, None for a static sensor

    @property
    def moving(self) -> bool:
        """Whether the sensor rides the robot."""
        return self.motion is not None

    def sweep_start_s(self, index: int) -> float:
        """Simulated time at which sweep ``index`` starts."""
        return FIRST_SWEEP_S + index / self.sensor.info.frequency_hz

    def column_times_s(self, index: int) -> npt.NDArray[np.float64]:
        """Simulated time of each measurement column of sweep ``index``."""
        width = self.sensor.columns
        period = 1.0 / self.sensor.info.frequency_hz
        return self.sweep_start_s(index) + np.arange(width, dtype=np.float64) * (period / width)

    def clock_ns(self, t_s: npt.NDArray[np.float64]) -> npt.NDArray[np.int64]:
        """Sensor-clock time of simulated times (to the microsecond, so 50 Hz grids stay exact)."""
        microseconds = np.rint((np.asarray(t_s) - FIRST_SWEEP_S) * 1e6).astype(np.int64)
        return self.clock_start_ns + microseconds * 1000

    def column_timestamps_ns(self, index: int) -> npt.NDArray[np.int64]:
        """Sensor-clock timestamps of each measurement column of sweep ``index``."""
        width = self.sensor.columns
        period = self.sensor.period_ns * (1.0 + self.clock_drift)
        offsets = np.rint((index + np.arange(width) / width) * period).astype(np.int64)
        return self.clock_start_ns + offsets


#: Dust next to walls and floors comes this close to the surface behind it (m).
NEAR_DUST_GAP_M = 0.05


def _releases(
    spec: RecordingSpec,
    subset: SubsetSpec,
    rng: np.random.Generator,
    motion: PlanarMotion | None,
    zone: tuple[tuple[float, float, float], tuple[float, float, float]],
    *,
    outdoor: bool,
) -> list[Release]:
    """Dust releases after the lead-in: handfuls thrown in ``zone``, or the blower.

    The blower (moving subset) is set up ahead of the robot, to its left,
    blowing across its path; its dust zone is in the robot's frame.
    """
    releases: list[Release] = []
    if spec.clean or spec.releases == 0:
        return releases
    lo, hi = (np.asarray(corner, dtype=np.float64) for corner in zone)
    start = FIRST_SWEEP_S + spec.lead_in_s + 0.3
    window = max(spec.duration_s - spec.lead_in_s - 1.0, 0.5)
    for number in range(spec.releases):
        t_start = start + number * window / spec.releases + rng.uniform(0.0, 0.4)
        local = rng.uniform(lo, hi)
        mass = (subset.release_mass if spec.release_mass is None else spec.release_mass) * rng.uniform(0.7, 1.3)
        if motion is not None:
            x, y, yaw = (float(value[0]) for value in motion.planar([t_start]))
            rotation = yaw_rotation(np.array([yaw]))[0]
            px, py, pz = (float(value) for value in rotation @ local + np.array([x, y, 0.0]))
            vx, vy, vz = (float(value) for value in rotation @ np.array([0.4, -2.5, 0.5]))
            releases.append(
                Release(
                    (px, py, pz),
                    t_start,
                    rng.uniform(2.5, 4.0),
                    mass,
                    velocity=(vx, vy, vz),
                    spread_mps=0.5,
                    puffs_per_s=6.0,
                    sigma0_m=0.3,
                    diffusivity=0.15,
                    settling_mps=0.02,
                    lifetime_s=6.0,
                )
            )
        else:
            px, py, pz = (float(value) for value in local)
            velocity = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.2, 0.7))
            releases.append(
                Release(
                    (px, py, pz),
                    t_start,
                    rng.uniform(1.5, 3.0),
                    mass,
                    velocity=velocity,
                    diffusivity=0.15 if outdoor else 0.06,
                )
            )
    return releases


def _scene_with_walk(scene: Scene, spec: RecordingSpec) -> Scene:
    """The scene with its person crossing once after the lead-in, or nobody; plus its confounders if asked.

    Confounders include machine parts that move after the lead-in: they replace their static box.
    """
    movers: list[Mover] = []
    if spec.person and scene.movers:
        template = scene.movers[0]
        length = float(np.hypot(template.end[0] - template.start[0], template.end[1] - template.start[1]))
        t_start = FIRST_SWEEP_S + spec.lead_in_s + 0.35 * (spec.duration_s - spec.lead_in_s)
        movers.append(replace(template, t_start_s=t_start, t_end_s=t_start + length / WALK_MPS))
    boxes = scene.boxes
    if spec.confounders:
        offset = FIRST_SWEEP_S + spec.lead_in_s
        movers.extend(
            replace(
                mover,
                t_start_s=mover.t_start_s + offset,
                t_end_s=mover.t_end_s + offset,
                t_leave_s=None if mover.t_leave_s is None else mover.t_leave_s + offset,
            )
            for mover in scene.confounders
        )
        replaced = {mover.replaces for mover in scene.confounders if mover.replaces}
        boxes = tuple(box for box in boxes if box.name not in replaced)  # machine parts move instead
    return replace(scene, boxes=boxes, movers=tuple(movers))


def _all_releases(
    spec: RecordingSpec, subset: SubsetSpec, scene: Scene, rng: np.random.Generator, motion: PlanarMotion | None
) -> list[Release]:
    """The scene's releases, then (with ``near_surface_dust``) as many again next to a wall or the floor."""
    releases = _releases(spec, subset, rng, motion, scene.dust_zone, outdoor=scene.outdoor)
    if spec.near_surface_dust and scene.near_dust_zone is not None:
        releases += _releases(spec, subset, rng, motion, scene.near_dust_zone, outdoor=scene.outdoor)
    return releases


def plan_recording(
    spec: RecordingSpec, subset: SubsetSpec, seed: int, *, data_dir: Path | None = None
) -> RecordingPlan:
    """Draw everything random about a recording once, from its stable seed."""
    base = stable_seed(seed, spec.name)
    rng = np.random.default_rng([base, 0])
    sensor = make_sensor(
        spec.sensor.beams,
        spec.sensor.mode,
        spec.sensor.profile,
        data_dir=data_dir,
        serial=str(992100000000 + stable_seed(seed, subset.name, spec.sensor) % 100000),
    )
    scene = _scene_with_walk(SCENES[subset.scene](), spec)
    rate = sensor.info.frequency_hz
    moving = subset.kind == "moving"
    sweeps = max(1, int(spec.duration_s * rate))
    day = stable_seed(seed, spec.name, "clock") % (30 * 86400)
    motion = drive_motion(Drive(), FIRST_SWEEP_S + spec.duration_s + 1.0) if moving else None
    return RecordingPlan(
        spec=spec,
        subset=subset,
        scene=scene,
        sensor=sensor,
        puffs=make_puffs(_all_releases(spec, subset, scene, rng, motion), scene, rng),
        seed=base,
        sweeps=sweeps,
        lead_in_sweeps=min(sweeps, int(np.ceil(spec.lead_in_s * rate))),
        first_frame_id=int(rng.integers(0, 1 << 16)),
        clock_start_ns=CAMPAIGN_START_NS + day * 1_000_000_000 if moving else int(rng.uniform(30.0, 900.0) * 1e9),
        wall_start_ns=CAMPAIGN_START_NS + day * 1_000_000_000,
        clock_drift=0.0 if moving else float(rng.normal(0.0, 2e-5)),
        motion=motion,
    )


def sensor_pose_columns(plan: RecordingPlan, index: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """World-from-sensor rotation (W, 3, 3) and translation (W, 3) per measurement column."""
    assert plan.motion is not None
    rotation, translation = plan.motion.pose(plan.column_times_s(index))
    mount = np.asarray(BASE_TO_SENSOR, dtype=np.float64)
    return rotation, translation + rotation @ mount


def simulate_sweeps(plan: RecordingPlan) -> Iterator[Sweep]:
    """The recording's sweeps in time order (only complete sweeps)."""
    sensor = plan.sensor
    static_boxes = plan.scene.static_boxes()
    ghost_draw = np.random.default_rng([stable_seed(plan.scene.name, sensor.beams, sensor.columns), 1]).uniform(
        0.0, 1.0, sensor.beams * sensor.columns
    )
    fixed_view = None
    if not plan.moving:
        origin, direction = rays_in_world(sensor, np.eye(3), np.asarray(plan.scene.sensor_position))
        fixed_view = static_view(static_boxes, origin, direction, ghost_draw)
    for index in range(plan.sweeps):
        rng = np.random.default_rng([plan.seed, 1, index])
        if plan.moving:
            rotation, translation = sensor_pose_columns(plan, index)
            origin, direction = rays_in_world(sensor, rotation, translation)
            view = static_view(static_boxes, origin, direction, ghost_draw)
        else:
            assert fixed_view is not None
            view = fixed_view
        t_mid = plan.sweep_start_s(index) + 0.5 / sensor.info.frequency_hz
        conditions = Conditions(
            view=view,
            movers=plan.scene.movers_at(t_mid),
            puffs=puffs_at(plan.puffs, t_mid),
            ambient=plan.scene.ambient,
            echoes=sensor.echoes,
            **({"dust_gap_abs_m": NEAR_DUST_GAP_M, "dust_gap_rel": 0.0} if plan.spec.near_surface_dust else {}),
            second_dust_share=plan.spec.second_dust_share,
        )
        returns = simulate_returns(origin, direction, conditions, rng)
        frame_id = plan.first_frame_id + index
        yield to_sweep(sensor, returns, index, frame_id, plan.column_timestamps_ns(index))
