"""Simulated dusty recordings with ground truth, written as the real sensor stack writes them.

:func:`~dustdata.simulate.writer.simulate` writes a preset's raw recordings
(Ouster PCAPs for static sensors, ROS bags for the robot), the true label of
every return and the ``dataset.toml`` that builds them. The modules, from the
bottom: :mod:`.sensor` (real OS0 beams), :mod:`.scenes` (boxes and the ray
tracer), :mod:`.dust` (plumes and optical depth), :mod:`.sweep` (one sweep of
returns), :mod:`.drive` (the true drive and its wheel odometry),
:mod:`.recording` (one recording's plan and sweeps), :mod:`.raw` (PCAPs and
bags), :mod:`.presets` and :mod:`.writer`. Lidar packets are encoded by
:mod:`dustdata.formats.ouster.encode`, poses leave the drive as
:class:`dustdata.poses.Trajectory`, and the truth files are written through
:mod:`dustdata.dataset.truth`, the home of their schemas.
"""

from __future__ import annotations
