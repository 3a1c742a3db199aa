"""Processing steps: pure functions over Frames."""

from __future__ import annotations
