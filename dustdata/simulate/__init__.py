"""Simulated dusty recordings with ground truth, written as the real sensor stack writes them.

:func:`~dustdata.simulate.writer.simulate` writes a preset's raw recordings
(Ouster PCAPs for static sensors, ROS bags for the robot), the true label of
every return and the ``dataset.toml`` that builds them. The modules, from the
bottom: :mod:`.sensor` (real OS0 beams), :mod:`.scenes` (boxes and the ray
tracer), :mod:`.dust` (plumes and optical depth), :mod:`.sweep` (one sweep of
returns), :mod:`.encode` (lidar packets), :mod:`.trajectory` (drive and
odometry), :mod:`.recording` (one recording's plan and sweeps), :mod:`.raw`
and :mod:`.truth` (files), :mod:`.presets` and :mod:`.writer`.
"""

from __future__ import annotations
