"""The robot's true drive over flat ground, and wheel odometry that drifts away from it.

The true trajectory is planar and smooth (a wide circle with a gentle weave at walking speed);
odometry integrates the true speed and turn rate with a scale error, a yaw
rate bias and noise, as wheel odometry does, starting from the true start pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

#: Integration step of the true trajectory (s).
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
class Trajectory:
    """A planar trajectory sampled on a fine grid: time (s), x, y, heading and their rates."""

    t_s: npt.NDArray[np.float64]
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    yaw: npt.NDArray[np.float64]
    speed: npt.NDArray[np.float64]
    yaw_rate: npt.NDArray[np.float64]

    def planar(self, t_s: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], ...]:
        """x, y and heading at times ``t_s`` (linear interpolation on the fine grid)."""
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


def drive_trajectory(drive: Drive, duration_s: float) -> Trajectory:
    """Integrate the drive on a fine grid: smooth start, then a wide left circle with a weave."""
    t = np.arange(0.0, duration_s + 1.0, STEP_S)
    ramp = np.clip((t - drive.depart_s) / drive.accelerate_s, 0.0, 1.0)
    speed = drive.speed_mps * ramp * ramp * (3.0 - 2.0 * ramp)
    turned = np.concatenate([[0.0], np.cumsum(speed[:-1] / drive.turn_radius_m * STEP_S)])
    yaw = drive.heading_rad + turned + drive.weave_rad * np.sin(2.0 * np.pi * t / drive.weave_period_s)
    yaw_rate = np.gradient(yaw, t)
    x = drive.start_xy[0] + np.concatenate([[0.0], np.cumsum(speed[:-1] * np.cos(yaw[:-1]) * STEP_S)])
    y = drive.start_xy[1] + np.concatenate([[0.0], np.cumsum(speed[:-1] * np.sin(yaw[:-1]) * STEP_S)])
    return Trajectory(t_s=t, x=x, y=y, yaw=yaw, speed=speed, yaw_rate=yaw_rate)


def yaw_rotation(yaw: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotations about z, (n, 3, 3)."""
    cos, sin = np.cos(yaw), np.sin(yaw)
    rotation = np.zeros((len(yaw), 3, 3))
    rotation[:, 0, 0], rotation[:, 0, 1] = cos, -sin
    rotation[:, 1, 0], rotation[:, 1, 1] = sin, cos
    rotation[:, 2, 2] = 1.0
    return rotation


def yaw_quaternion(yaw: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Quaternions (x, y, z, w) of rotations about z, (n, 4)."""
    half = np.asarray(yaw, dtype=np.float64) / 2.0
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=1)


@dataclass(frozen=True)
class Odometry:
    """Odometry samples: times (s), the drifting planar pose estimate and the measured rates."""

    t_s: npt.NDArray[np.float64]
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    yaw: npt.NDArray[np.float64]
    speed: npt.NDArray[np.float64]
    yaw_rate: npt.NDArray[np.float64]


def wheel_odometry(truth: Trajectory, duration_s: float, rng: np.random.Generator) -> Odometry:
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
    return Odometry(t_s=t, x=x, y=y, yaw=yaw, speed=measured_speed, yaw_rate=measured_rate)
