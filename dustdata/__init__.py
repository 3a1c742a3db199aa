"""dustdata: turn dusty LiDAR recordings into labeled, versioned datasets."""

from __future__ import annotations

__version__ = "0.1.0"
