"""The robot's true drive over flat ground, and wheel odometry that drifts away from it.

The driving model works in simulated seconds on its own sample grid: the true
motion is planar and smooth (a wide circle with a gentle weave at walking
speed), integrated on a fine grid; odometry integrates the true speed and turn
rate with a scale error, a yaw rate bias and noise, as wheel odometry does,
starting from the true start pose. Both are a :class:`PlanarMotion`; what leaves
the model, stamped on a recording's clock, is a :class:`~dustdata.poses.Trajectory`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dustdata.poses import Trajectory, yaw_rotation

if TYPE_CHECKING:
    import numpy.typing as npt

#: Integration step of the true motion (s).
STEP_S = 1e-3
#: Odometry rate (Hz).
ODOMETRY_HZ = 50


@dataclass(frozen=True)
class Drive:
    """How the robot moves: speed, start, heading, weave and when it sets off (seconds)."""

    speed_mps: float = 0.7
    start_xy: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    turn_radius_m: float = 14.0
    weave_rad: float = 0.08
    weave_period_s: float = 9.0
    depart_s: float = 0.5
    accelerate_s: float = 1.5


@dataclass(frozen=True)
class PlanarMotion:
    """Motion on the ground plane at samples in simulated time (s): x, y, heading and their rates.

    Between samples x, y and the heading are interpolated linearly in seconds
    (the sweeps' rays and the truth trajectory are made of these values, which
    SLERP in nanoseconds would not reproduce bit for bit); the speed and turn
    rate are what moved the robot (true) or what the wheels measured (odometry).
    """

    t_s: npt.NDArray[np.float64]
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    yaw: npt.NDArray[np.float64]
    speed: npt.NDArray[np.float64]
    yaw_rate: npt.NDArray[np.float64]

    def planar(self, t_s: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], ...]:
        """x, y and heading at times ``t_s``."""
        times = np.asarray(t_s, dtype=np.float64)
        return (
            np.interp(times, self.t_s, self.x),
            np.interp(times, self.t_s, self.y),
            np.interp(times, self.t_s, self.yaw),
        )

    def pose(self, t_s: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """World-from-base rotations (n, 3, 3) and translations (n, 3) at times ``t_s``."""
        x, y, yaw = self.planar(t_s)
        return yaw_rotation(yaw), np.stack([x, y, np.zeros_like(x)], axis=1)

    def trajectory(
        self, t_ns: npt.ArrayLike, *, origin: str, parent_frame: str, t_s: npt.ArrayLike | None = None
    ) -> Trajectory:
        """``parent_frame <- base_link`` stamped ``t_ns``: at the samples, or at simulated times ``t_s``."""
        x, y, yaw = (self.x, self.y, self.yaw) if t_s is None else self.planar(t_s)
        return Trajectory.from_planar(t_ns, x, y, yaw, origin=origin, parent_frame=parent_frame)


def drive_motion(drive: Drive, duration_s: float) -> PlanarMotion:
    """Integrate the drive on a fine grid: smooth start, then a wide left circle with a weave."""
    t = np.arange(0.0, duration_s + 1.0, STEP_S)
    ramp = np.clip((t - drive.depart_s) / drive.accelerate_s, 0.0, 1.0)
    speed = drive.speed_mps * ramp * ramp * (3.0 - 2.0 * ramp)
    turned = np.concatenate([[0.0], np.cumsum(speed[:-1] / drive.turn_radius_m * STEP_S)])
    yaw = drive.heading_rad + turned + drive.weave_rad * np.sin(2.0 * np.pi * t / drive.weave_period_s)
    yaw_rate = np.gradient(yaw, t)
    x = drive.start_xy[0] + np.concatenate([[0.0], np.cumsum(speed[:-1] * np.cos(yaw[:-1]) * STEP_S)])
    y = drive.start_xy[1] + np.concatenate([[0.0], np.cumsum(speed[:-1] * np.sin(yaw[:-1]) * STEP_S)])
    return PlanarMotion(t_s=t, x=x, y=y, yaw=yaw, speed=speed, yaw_rate=yaw_rate)


def wheel_odometry(truth: PlanarMotion, duration_s: float, rng: np.random.Generator) -> PlanarMotion:
    """50 Hz odometry: true speed with a scale error, turn rate with a bias, both noisy."""
    t = np.arange(0.0, duration_s + 0.5 / ODOMETRY_HZ, 1.0 / ODOMETRY_HZ)
    step = 1.0 / ODOMETRY_HZ
    speed = np.interp(t, truth.t_s, truth.speed)
    yaw_rate = np.interp(t, truth.t_s, truth.yaw_rate)
    scale = 1.0 + rng.normal(0.0, 0.004)
    bias = rng.normal(0.0, 4e-4)
    measured_speed = speed * scale + rng.normal(0.0, 0.003, len(t)) * (speed > 0)
    measured_rate = yaw_rate + bias + rng.normal(0.0, 0.002, len(t))
    yaw = truth.yaw[0] + np.concatenate([[0.0], np.cumsum(measured_rate[:-1] * step)])
    x = truth.x[0] + np.concatenate([[0.0], np.cumsum(measured_speed[:-1] * np.cos(yaw[:-1]) * step)])
    y = truth.y[0] + np.concatenate([[0.0], np.cumsum(measured_speed[:-1] * np.sin(yaw[:-1]) * step)])
    return PlanarMotion(t_s=t, x=x, y=y, yaw=yaw, speed=measured_speed, yaw_rate=measured_rate)
