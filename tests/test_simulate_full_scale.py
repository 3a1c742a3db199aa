"""The full-scale preset has UCHILE-Dust's Table 3 shape, computed from its specs and plans (not simulated)."""

from __future__ import annotations

import tomllib
from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from dustdata.simulate.presets import FULL_SCALE_SIZES, get_preset, split_sweeps
from dustdata.simulate.recording import plan_recording
from dustdata.simulate.writer import dataset_toml

#: Table 3 of the paper: recordings and point clouds per subset.
TABLE_3 = {
    "interior-1": (10, 1874),
    "interior-2": (12, 1740),
    "exterior-1": (10, 1529),
    "exterior-2": (13, 1885),
    "caren": (13, 7089),
}


def test_full_scale_sizes_are_table_3() -> None:
    assert FULL_SCALE_SIZES == TABLE_3
    assert sum(clouds for _, clouds in TABLE_3.values()) == 14_117


def test_each_subset_has_table_3s_recordings_and_point_clouds_as_the_build_selects_them() -> None:
    preset = get_preset("uchile-full-scale")
    config = tomllib.loads(dataset_toml(preset, 0, 1.0))
    recordings: Counter[str] = Counter()
    clouds: Counter[str] = Counter()
    for entry in config["recordings"]:
        spec = preset.recording(entry["name"])
        plan = plan_recording(spec, preset.subset(spec.subset), 0)
        first = int(entry.get("frames", "0:").split(":")[0])
        assert ("frames" in entry) == isinstance(entry["reference"].get("frames"), str)
        recordings[spec.subset] += 1
        clouds[spec.subset] += plan.sweeps - first
        assert spec.built_sweeps == plan.sweeps - first
    assert {name: (recordings[name], clouds[name]) for name in TABLE_3} == TABLE_3


def test_recordings_last_15_s_to_2_min_and_carry_dust() -> None:
    preset = get_preset("uchile-full-scale")
    for spec in preset.recordings:
        assert 15.0 <= spec.duration_s <= 120.0, spec.name
        assert spec.clean or spec.releases >= 1
        assert spec.clean or spec.release_mass is not None
    clean = [spec.name for spec in preset.recordings if spec.clean]
    assert clean == ["caren-clean"]  # the static subsets' references are their lead-ins


def test_split_sweeps_sums_exactly_and_keeps_the_minimum() -> None:
    for total, count, minimum in ((1874, 10, 130), (7089, 13, 150), (281, 2, 130), (150, 1, 150)):
        sweeps = split_sweeps(total, count, minimum)
        assert sum(sweeps) == total
        assert len(sweeps) == count
        assert min(sweeps) >= minimum
        assert count == 1 or max(sweeps) > min(sweeps)  # unequal lengths


def test_a_recordings_release_mass_overrides_its_subsets() -> None:
    preset = get_preset("uchile-mini")
    spec = preset.recording("int1-r01")
    subset = preset.subset(spec.subset)
    own = plan_recording(spec, subset, 0)
    doubled = plan_recording(replace(spec, release_mass=2.0 * subset.release_mass), subset, 0)
    assert own.puffs.mass.sum() > 0
    assert np.allclose(doubled.puffs.mass, 2.0 * own.puffs.mass, rtol=1e-12)
    np.testing.assert_array_equal(doubled.puffs.t_release, own.puffs.t_release)


@pytest.mark.parametrize("scale", [0.25, 0.5])
def test_scaling_the_full_scale_preset_keeps_its_recordings(scale: float) -> None:
    preset = get_preset("uchile-full-scale")
    scaled = preset.scaled(scale)
    assert [spec.name for spec in scaled.recordings] == [spec.name for spec in preset.recordings]
    built = sum(spec.built_sweeps for spec in scaled.recordings)
    assert 0.8 * scale * 14_117 < built < 1.1 * scale * 14_117
