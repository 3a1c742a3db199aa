"""Shared fixtures: where the real test data lives."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
OUSTER_DATA = SHARED_DATA / "ouster"
ROSBAG_DATA = SHARED_DATA / "rosbag"
OUSTER_STEMS = ("OS-0-32-U1_v2.2.0_1024x10", "OS-0-128-U1_v2.3.0_1024x10", "OS-1-32-G_v2.1.1_1024x10")
DUAL_STEM = "OS-0-32-U1_v2.2.0_1024x10"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    assert SHARED_DATA.is_dir(), f"test data missing at {SHARED_DATA}"
    return SHARED_DATA
