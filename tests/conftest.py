"""Shared fixtures: where the real test data lives."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
OUSTER_DATA = SHARED_DATA / "ouster"
ROSBAG_DATA = SHARED_DATA / "rosbag"
OUSTER_STEMS = ("OS-0-32-U1_v2.2.0_1024x10", "OS-0-128-U1_v2.3.0_1024x10", "OS-1-32-G_v2.1.1_1024x10")
DUAL_STEM = "OS-0-32-U1_v2.2.0_1024x10"
#: Where the side venvs of the consumers live (the project root, as .ci/*.sh make them).
VENVS = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    assert SHARED_DATA.is_dir(), f"test data missing at {SHARED_DATA}"
    return SHARED_DATA


def side_python(tool: str, variable: str, default: Path, installer: str) -> Path:
    """The interpreter of a consumer's side venv: ``$variable``, else ``default``.

    Missing, a test fails in CI (which always installs it with ``installer``) and skips elsewhere.
    """
    candidate = Path(os.environ.get(variable, default))
    if not candidate.exists():
        if os.environ.get("CI"):
            pytest.fail(f"CI must provide {tool}: {candidate} missing (see {installer})")
        pytest.skip(f"{tool} interpreter {candidate} not present (run {installer} or set {variable})")
    return candidate


@pytest.fixture(scope="session")
def ouster_python() -> Path:
    """The ouster-sdk venv (its pins conflict with ours; .ci/run installs it)."""
    return side_python("ouster-sdk", "OUSTER_PYTHON", Path("/work/ouster-venv/bin/python"), ".ci/run")


@pytest.fixture(scope="session")
def labelcloud_python() -> Path:
    """The labelCloud venv, whose handlers read and write our projects."""
    return side_python(
        "labelCloud", "LABELCLOUD_PYTHON", VENVS / ".venv-labelcloud" / "bin" / "python", ".ci/labelcloud-venv.sh"
    )


@pytest.fixture(scope="session")
def datasets_python() -> Path:
    """The Hugging Face `datasets` venv, which loads our Parquet exports and releases."""
    return side_python(
        "datasets", "DATASETS_PYTHON", VENVS / ".venv-datasets" / "bin" / "python", ".ci/datasets-venv.sh"
    )


@pytest.fixture(scope="session")
def mlcroissant_python() -> Path:
    """The mlcroissant venv, which validates and loads a release's croissant.json."""
    return side_python(
        "mlcroissant", "MLCROISSANT_PYTHON", VENVS / ".venv-mlcroissant" / "bin" / "python", ".ci/mlcroissant-venv.sh"
    )
