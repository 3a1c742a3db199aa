"""Frame-to-frame transforms for a moving sensor: one sweep expressed in another's sensor frame."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from dustdata.poses import frame_xyz, invert_pose, xyz_columns

if TYPE_CHECKING:
    from dustdata.frame import Frame


def transform_into(frame_prev: Frame, frame_cur: Frame) -> Frame:
    """Frame t-1's points expressed in frame t's sensor frame (``T_cur^-1 T_prev p``).

    The result keeps ``frame_prev``'s identity and columns but takes ``frame_cur``'s
    pose and coordinate frame, so it can be overlaid on ``frame_cur`` directly.
    """
    relative = invert_pose(frame_cur.pose) @ np.asarray(frame_prev.pose, dtype=np.float64)
    moved = frame_xyz(frame_prev) @ relative[:3, :3].T + relative[:3, 3]
    return replace(
        frame_prev,
        points={**frame_prev.points, **xyz_columns(moved)},
        pose=np.asarray(frame_cur.pose, dtype=np.float64).copy(),
        coord_frame=frame_cur.coord_frame,
        attrs={**frame_prev.attrs, "expressed_in_frame": str(frame_cur.frame)},
    )
