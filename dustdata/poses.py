"""Sensor poses over time: rigid transforms, one Trajectory type, interpolation, motion compensation.

A :class:`Trajectory` holds timestamped poses of a moving body (``odom <- base_link``
from ``nav_msgs/Odometry`` or ``/tf``, or a simulated drive on the ground plane) plus a
constant right factor (``base_link <- sensor`` from ``/tf_static`` or the config), so :meth:`Trajectory.pose_at` gives
``world <- sensor`` at any time inside the recorded span. The constant factor is applied
after interpolating, which is how ROS composes a moving and a static transform. Poses are
never extrapolated: a time outside the span is an error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import OdometryError

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping

    import numpy.typing as npt

    from dustdata.frame import Frame

FloatArray = np.ndarray[Any, np.dtype[np.float64]]

#: Below this angle between two samples SLERP degenerates to a normalized lerp.
_SLERP_MIN_ANGLE = 1e-9


def _identity() -> FloatArray:
    return np.eye(4, dtype=np.float64)


def quaternion_to_matrix(quaternions: npt.ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) in ROS order x, y, z, w."""
    q = np.asarray(quaternions, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rotation = np.empty((*q.shape[:-1], 3, 3), dtype=np.float64)
    rotation[..., 0, 0] = 1 - 2 * (y * y + z * z)
    rotation[..., 0, 1] = 2 * (x * y - z * w)
    rotation[..., 0, 2] = 2 * (x * z + y * w)
    rotation[..., 1, 0] = 2 * (x * y + z * w)
    rotation[..., 1, 1] = 1 - 2 * (x * x + z * z)
    rotation[..., 1, 2] = 2 * (y * z - x * w)
    rotation[..., 2, 0] = 2 * (x * z - y * w)
    rotation[..., 2, 1] = 2 * (y * z + x * w)
    rotation[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return rotation


def matrix_to_quaternion(rotation: npt.ArrayLike) -> FloatArray:
    """Unit quaternion (x, y, z, w) with w >= 0 of one 3x3 rotation matrix."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    candidates = np.array([trace, m[0, 0], m[1, 1], m[2, 2]])
    best = int(np.argmax(candidates))
    if best == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif best == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif best == 2:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    quaternion = np.asarray(q, dtype=np.float64)
    quaternion /= np.linalg.norm(quaternion)
    return quaternion if quaternion[3] >= 0 else -quaternion


def pose_matrix(translation: npt.ArrayLike, quaternion: npt.ArrayLike) -> FloatArray:
    """4x4 transform (or a stack of them) from translations (..., 3) and quaternions (..., 4)."""
    t = np.asarray(translation, dtype=np.float64)
    q = np.asarray(quaternion, dtype=np.float64)
    pose = np.zeros((*t.shape[:-1], 4, 4), dtype=np.float64)
    pose[..., :3, :3] = quaternion_to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True))
    pose[..., :3, 3] = t
    pose[..., 3, 3] = 1.0
    return pose


def invert_pose(pose: npt.ArrayLike) -> FloatArray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    p = np.asarray(pose, dtype=np.float64)
    inverse = np.zeros_like(p)
    rotation_t = np.swapaxes(p[..., :3, :3], -1, -2)
    inverse[..., :3, :3] = rotation_t
    inverse[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation_t, p[..., :3, 3])
    inverse[..., 3, 3] = 1.0
    return inverse


def yaw_rotation(yaw: npt.ArrayLike) -> FloatArray:
    """Rotations (n, 3, 3) about z by the angles ``yaw`` (n,), radians."""
    angle = np.asarray(yaw, dtype=np.float64)
    cos, sin = np.cos(angle), np.sin(angle)
    rotation = np.zeros((len(angle), 3, 3))
    rotation[:, 0, 0], rotation[:, 0, 1] = cos, -sin
    rotation[:, 1, 0], rotation[:, 1, 1] = sin, cos
    rotation[:, 2, 2] = 1.0
    return rotation


def yaw_quaternion(yaw: npt.ArrayLike) -> FloatArray:
    """Quaternions (n, 4), x y z w, of rotations about z by the angles ``yaw`` (n,), radians."""
    half = np.asarray(yaw, dtype=np.float64) / 2.0
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=1)


def _sign_continuous(quaternions: FloatArray) -> FloatArray:
    """Quaternions (n, 4) each sign-aligned with its predecessor, so SLERP between neighbours takes the short way."""
    flips = np.einsum("ij,ij->i", quaternions[1:], quaternions[:-1]) < 0
    signs = np.cumprod(np.where(np.append(False, flips), -1.0, 1.0))
    aligned: FloatArray = quaternions * signs[:, None]
    return aligned


def slerp(q0: FloatArray, q1: FloatArray, fraction: FloatArray) -> FloatArray:
    """Spherical linear interpolation of quaternion pairs (n, 4) at fractions (n,).

    Pairs must already lie in the same hemisphere (non-negative dot product).
    """
    dot = np.clip(np.einsum("ij,ij->i", q0, q1), -1.0, 1.0)
    angle = np.arccos(dot)
    small = angle < _SLERP_MIN_ANGLE
    sin_angle = np.where(small, 1.0, np.sin(angle))
    w0 = np.where(small, 1.0 - fraction, np.sin((1.0 - fraction) * angle) / sin_angle)
    w1 = np.where(small, fraction, np.sin(fraction * angle) / sin_angle)
    q = w0[:, None] * q0 + w1[:, None] * q1
    result: FloatArray = q / np.linalg.norm(q, axis=1, keepdims=True)
    return result


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses ``parent <- child`` with a constant right factor ``tail``.

    ``times_ns`` is strictly increasing; ``quaternions`` (x, y, z, w) are unit length
    and sign-aligned with their predecessor so SLERP takes the short way.
    :meth:`pose_at` returns ``pose(t) @ tail``. ``origin`` names where the poses
    came from (file and topic) for error messages.
    """

    times_ns: npt.NDArray[np.int64]
    translations: FloatArray
    quaternions: FloatArray
    origin: str
    parent_frame: str = "odom"
    child_frame: str = "base_link"
    tail: FloatArray = field(default_factory=_identity)

    @classmethod
    def from_arrays(
        cls,
        times_ns: npt.ArrayLike,
        translations: npt.ArrayLike,
        quaternions: npt.ArrayLike,
        *,
        origin: str,
        parent_frame: str = "odom",
        child_frame: str = "base_link",
    ) -> Trajectory:
        """Build from samples in any order; duplicate times keep the last sample."""
        times = np.asarray(times_ns, dtype=np.int64).reshape(-1)
        t = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
        if not len(times) == len(t) == len(q):
            raise OdometryError(f"{origin}: {len(times)} times, {len(t)} translations, {len(q)} rotations")
        norms = np.linalg.norm(q, axis=1)
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q)) and np.all(norms > 0.5)):
            raise OdometryError(f"{origin}: odometry holds non-finite positions or invalid quaternions")
        order = np.argsort(times, kind="stable")
        times, t, q = times[order], t[order], q[order] / norms[order, None]
        keep = np.append(times[1:] != times[:-1], True)
        times, t, q = times[keep], t[keep], q[keep]
        if len(times) < 2:
            raise OdometryError(f"{origin}: odometry needs at least two poses at distinct times, found {len(times)}")
        return cls(times, t, _sign_continuous(q), origin, parent_frame, child_frame)

    @classmethod
    def from_planar(
        cls,
        times_ns: npt.ArrayLike,
        x: npt.ArrayLike,
        y: npt.ArrayLike,
        yaw: npt.ArrayLike,
        *,
        origin: str,
        parent_frame: str = "odom",
        child_frame: str = "base_link",
    ) -> Trajectory:
        """Poses of a body on the ground plane: at ``(x, y, 0)``, turned by ``yaw`` (radians) about z.

        Times must be strictly increasing. A heading's quaternion is unit length by
        construction and is kept as computed (not renormalized), so what is written
        from the trajectory carries exactly these values.
        """
        times = np.asarray(times_ns, dtype=np.int64).reshape(-1)
        x_m, y_m, heading = (np.asarray(values, dtype=np.float64).reshape(-1) for values in (x, y, yaw))
        if not len(times) == len(x_m) == len(y_m) == len(heading):
            raise OdometryError(f"{origin}: {len(times)} times, {len(x_m)} x, {len(y_m)} y, {len(heading)} headings")
        if len(times) < 2 or not np.all(np.diff(times) > 0):
            raise OdometryError(f"{origin}: planar poses need at least two strictly increasing times")
        translations = np.stack([x_m, y_m, np.zeros_like(x_m)], axis=1)
        if not (np.all(np.isfinite(translations)) and np.all(np.isfinite(heading))):
            raise OdometryError(f"{origin}: planar poses hold non-finite positions or headings")
        quaternions = _sign_continuous(yaw_quaternion(heading))
        return cls(times, translations, quaternions, origin, parent_frame, child_frame)

    def with_tail(self, tail: npt.ArrayLike) -> Trajectory:
        """The same motion with a constant transform (e.g. ``base_link <- sensor``) applied after it."""
        return Trajectory(
            self.times_ns,
            self.translations,
            self.quaternions,
            self.origin,
            self.parent_frame,
            self.child_frame,
            np.asarray(tail, dtype=np.float64).reshape(4, 4),
        )

    @property
    def span(self) -> tuple[int, int]:
        """First and last sample time, ns."""
        return int(self.times_ns[0]), int(self.times_ns[-1])

    def covers(self, times_ns: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether each time lies inside the span (poses there need no extrapolation)."""
        t = np.asarray(times_ns, dtype=np.int64)
        inside: npt.NDArray[np.bool_] = (t >= self.times_ns[0]) & (t <= self.times_ns[-1])
        return inside

    def pose_at(self, times_ns: int | npt.ArrayLike) -> FloatArray:
        """``parent <- child`` at ``times_ns`` (scalar -> 4x4, array of n -> n x 4 x 4).

        Raises:
            OdometryError: a time lies outside the odometry span.
        """
        t = np.asarray(times_ns, dtype=np.int64)
        if t.ndim == 0 and self.times_ns[0] <= t <= self.times_ns[-1]:
            return self._pose_at_one(int(t))
        flat = t.reshape(-1)
        if not np.all(self.covers(flat)):
            outside = flat[~self.covers(flat)]
            first, last = self.span
            raise OdometryError(
                f"{self.origin}: no pose at {int(outside[0])} ns, odometry covers {first}..{last} ns (no extrapolation)"
            )
        index = np.clip(np.searchsorted(self.times_ns, flat, side="right") - 1, 0, len(self.times_ns) - 2)
        t0 = self.times_ns[index]
        dt = (self.times_ns[index + 1] - t0).astype(np.float64)
        fraction = (flat - t0).astype(np.float64) / dt
        translation = self.translations[index] + fraction[:, None] * (
            self.translations[index + 1] - self.translations[index]
        )
        rotation = slerp(self.quaternions[index], self.quaternions[index + 1], fraction)
        poses = pose_matrix(translation, rotation) @ self.tail
        if t.ndim == 0:
            single: FloatArray = poses[0]
            return single
        return poses.reshape(*t.shape, 4, 4)

    def _pose_at_one(self, time_ns: int) -> FloatArray:
        """:meth:`pose_at` of one time inside the span, in scalar arithmetic (a frame's pose, once per frame)."""
        times = self.times_ns
        index = min(max(int(np.searchsorted(times, time_ns, side="right")) - 1, 0), len(times) - 2)
        t0 = int(times[index])
        fraction = float(time_ns - t0) / float(int(times[index + 1]) - t0)
        a, b = self.translations[index].tolist(), self.translations[index + 1].tolist()
        translation = [a[axis] + fraction * (b[axis] - a[axis]) for axis in range(3)]
        q0, q1 = self.quaternions[index].tolist(), self.quaternions[index + 1].tolist()
        angle = math.acos(min(max(sum(u * v for u, v in zip(q0, q1, strict=True)), -1.0), 1.0))
        if angle < _SLERP_MIN_ANGLE:
            w0, w1 = 1.0 - fraction, fraction
        else:
            sin_angle = math.sin(angle)
            w0, w1 = math.sin((1.0 - fraction) * angle) / sin_angle, math.sin(fraction * angle) / sin_angle
        q = [w0 * u + w1 * v for u, v in zip(q0, q1, strict=True)]
        norm = math.sqrt(sum(value * value for value in q))
        x, y, z, w = (value / norm for value in q)
        pose = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), translation[0]],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), translation[1]],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), translation[2]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        result: FloatArray = pose @ self.tail
        return result


def from_odometry_messages(messages: Iterable[tuple[int, Any]], *, origin: str) -> Trajectory:
    """Trajectory ``header.frame_id <- child_frame_id`` of ``(time_ns, nav_msgs/Odometry)`` pairs.

    The caller picks the time (header stamp or bag receive time).
    """
    times: list[int] = []
    translations: list[tuple[float, float, float]] = []
    quaternions: list[tuple[float, float, float, float]] = []
    parent, child = "odom", "base_link"
    for time_ns, message in messages:
        pose = message.pose.pose
        times.append(time_ns)
        translations.append((pose.position.x, pose.position.y, pose.position.z))
        quaternions.append((pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w))
        parent = message.header.frame_id or parent
        child = message.child_frame_id or child
    if not times:
        raise OdometryError(f"{origin}: no odometry messages")
    return Trajectory.from_arrays(
        times, translations, quaternions, origin=origin, parent_frame=parent, child_frame=child
    )


def _transform_matrix(transform: Any) -> FloatArray:
    t, q = transform.translation, transform.rotation
    return pose_matrix([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])


def static_transform(transforms: Iterable[Any], parent: str, child: str, *, origin: str) -> FloatArray | None:
    """``parent <- child`` composed along a chain of ``geometry_msgs/TransformStamped``.

    Returns None when ``child`` does not hang below ``parent`` in the given tree.
    """
    edges: Mapping[str, tuple[str, FloatArray]] = {
        item.child_frame_id.lstrip("/"): (item.header.frame_id.lstrip("/"), _transform_matrix(item.transform))
        for item in transforms
    }
    target, frame = parent.lstrip("/"), child.lstrip("/")
    pose = _identity()
    visited: set[str] = set()
    while frame != target:
        if frame in visited:
            raise OdometryError(f"{origin}: transform tree has a cycle through {frame!r}")
        visited.add(frame)
        edge = edges.get(frame)
        if edge is None:
            return None
        frame, step = edge
        pose = step @ pose
    return pose


def from_tf(
    transforms: Iterable[tuple[int, Any]],
    *,
    parent: str,
    child: str,
    origin: str,
    tail: npt.ArrayLike | None = None,
) -> Trajectory:
    """Trajectory ``parent <- child`` from ``(time_ns, TransformStamped)`` pairs of ``/tf``.

    ``tail`` is the static ``child <- sensor`` transform (see :func:`static_transform`).
    """
    times: list[int] = []
    translations: list[tuple[float, float, float]] = []
    quaternions: list[tuple[float, float, float, float]] = []
    parent_name, child_name = parent.lstrip("/"), child.lstrip("/")
    for time_ns, item in transforms:
        if item.header.frame_id.lstrip("/") != parent_name or item.child_frame_id.lstrip("/") != child_name:
            continue
        t, q = item.transform.translation, item.transform.rotation
        times.append(time_ns)
        translations.append((t.x, t.y, t.z))
        quaternions.append((q.x, q.y, q.z, q.w))
    if not times:
        raise OdometryError(f"{origin}: no {parent} -> {child} transforms")
    trajectory = Trajectory.from_arrays(
        times, translations, quaternions, origin=origin, parent_frame=parent_name, child_frame=child_name
    )
    return trajectory if tail is None else trajectory.with_tail(tail)


def frame_xyz(frame: Frame) -> FloatArray:
    """A Frame's points as an (n, 3) float64 array."""
    return np.stack([frame.points["x"], frame.points["y"], frame.points["z"]], axis=1).astype(np.float64)


def xyz_columns(xyz: FloatArray) -> dict[str, npt.NDArray[Any]]:
    """An (n, 3) array as the Frame's float32 ``x``/``y``/``z`` columns."""
    return {
        "x": xyz[:, 0].astype(np.float32),
        "y": xyz[:, 1].astype(np.float32),
        "z": xyz[:, 2].astype(np.float32),
    }


def deskew(frame: Frame, trajectory: Trajectory) -> Frame:
    """Motion-compensate a sweep: every point moved into the sensor frame at ``t_start_ns``.

    ``p_ref = T(t_ref)^-1 T(t_i) p_i`` with ``T`` evaluated once per distinct point time
    (one per measurement column). Ranges keep their measured values; the result's
    ``attrs`` record ``deskewed`` and the reference time.

    Raises:
        OdometryError: a point time lies outside the trajectory's span.
    """
    if frame.n_points == 0:
        return frame.with_meta(attrs={**frame.attrs, "deskewed": "true", "deskew_ref_ns": str(frame.t_start_ns)})
    times, inverse = np.unique(frame.points["t_ns"], return_inverse=True)
    reference = trajectory.pose_at(frame.t_start_ns)
    relative = invert_pose(reference)[None] @ trajectory.pose_at(times)
    xyz = frame_xyz(frame)
    moved = np.einsum("nij,nj->ni", relative[inverse, :3, :3], xyz) + relative[inverse, :3, 3]
    return frame.with_points(**xyz_columns(moved)).with_meta(
        pose=reference,
        attrs={**frame.attrs, "deskewed": "true", "deskew_ref_ns": str(frame.t_start_ns)},
    )
