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


@pytest.fixture(scope="session")
def ouster_python() -> Path:
    """The interpreter of the separate ouster-sdk venv (CI installs it; never skipped there)."""
    import os

    candidate = Path(os.environ.get("OUSTER_PYTHON", "/work/ouster-venv/bin/python"))
    if not candidate.exists():
        if os.environ.get("CI"):
            pytest.fail(f"CI must provide ouster-sdk: {candidate} missing (see .ci/run)")
        pytest.skip(f"ouster-sdk interpreter {candidate} not present (set OUSTER_PYTHON)")
    return candidate


@pytest.fixture(scope="session")
def labelcloud_python() -> Path:
    """The interpreter of the separate labelCloud venv (.ci/labelcloud-venv.sh; never skipped in CI)."""
    import os

    default = Path(__file__).resolve().parents[1] / ".venv-labelcloud" / "bin" / "python"
    candidate = Path(os.environ.get("LABELCLOUD_PYTHON", default))
    if not candidate.exists():
        if os.environ.get("CI"):
            pytest.fail(f"CI must provide labelCloud: {candidate} missing (see .ci/labelcloud-venv.sh)")
        pytest.skip(
            f"labelCloud interpreter {candidate} not present (run .ci/labelcloud-venv.sh or set LABELCLOUD_PYTHON)"
        )
    return candidate
