"""Error paths of the build: dead workers, fail-fast with a pool, empty references, damaged partitions, the CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from build_faults import open_dying_scene
from test_build import FakeRay, build, make_dataset, tree_bytes

from dustdata.build.pipeline import build_dataset
from dustdata.cli import main
from dustdata.dataset.store import read_frames

import build_scene

STOPPED = "stopped at the first failure"


def test_a_worker_that_dies_fails_only_its_recording(tmp_path: Path) -> None:
    config = make_dataset(tmp_path / "data")
    out = tmp_path / "out"
    assert build(config, out, jobs=1).ok  # type: ignore[attr-defined]
    before = tree_bytes(out)
    build_scene.write_scene(tmp_path / "data" / "raw" / "s2.scene", frames=6, seed=2, die_at=2)
    result = build_dataset(config, out, jobs=2, force=True, opener=open_dying_scene)
    errors = {outcome.name: outcome.error for outcome in result.outcomes}
    assert errors["s1"] is None
    assert errors["m1"] is None
    assert "its worker process died" in errors["s2"]
    assert result.failed[0].stale  # the last good s2 is kept
    assert tree_bytes(out)["points/recording=s2/part-00000.parquet"] == before["points/recording=s2/part-00000.parquet"]
    assert not list(out.rglob("*.tmp-*"))


def test_fail_fast_with_a_pool_cancels_what_has_not_started(tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    raw.mkdir()
    # the failing recording has the biggest input, so it is handed out first
    build_scene.write_scene(raw / "bad.scene", frames=6, fail_at=0, padding="x" * 10_000)
    names = [f"r{index}" for index in range(7)]
    for index, name in enumerate(names):
        build_scene.write_scene(raw / f"{name}.scene", frames=6, seed=index, delay_s=0.05)
    recordings = "".join(
        f'[[recordings]]\nsubset = "s"\nname = "{name}"\npath = "raw/{name}.scene"\n'
        'reference = { frames = "0:2" }\nframes = "2:"\n\n'
        for name in ["bad", *names]
    )
    config = tmp_path / "dataset.toml"
    config.write_text(
        '[dataset]\nname = "many"\nversion = "1.0.0"\nlicense = "CC-BY-4.0"\n\n'
        '[[subsets]]\nname = "s"\nkind = "static"\n\n' + recordings,
        encoding="utf-8",
    )
    out = tmp_path / "out"
    result = build(config, out, jobs=2, fail_fast=True)
    errors = {outcome.name: outcome.error for outcome in result.outcomes}  # type: ignore[attr-defined]
    assert "truncated at frame 0" in errors["bad"]
    stopped = sorted(name for name in names if errors[name] is not None)
    built = sorted(name for name in names if errors[name] is None)
    assert stopped, "every recording ran: nothing was cancelled"
    assert all(STOPPED in errors[name] for name in stopped)
    assert built  # the ones already running finished
    assert sorted(set(read_frames(out).column("recording").to_pylist())) == built
    for name in stopped:
        assert not (out / "points" / f"recording={name}").exists()
    assert json.loads((out / "manifest.json").read_text())["failed"] == sorted(["bad", *stopped])


def test_ray_fail_fast_publishes_only_what_it_collected(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = make_dataset(tmp_path / "data")
    # the failing recording has the biggest input, so it is submitted and collected first
    build_scene.write_scene(tmp_path / "data" / "raw" / "s2.scene", frames=6, seed=2, fail_at=3, padding="x" * 10_000)
    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    out = tmp_path / "out"
    result = build(config, out, executor="ray", fail_fast=True)
    errors = {outcome.name: outcome.error for outcome in result.outcomes}  # type: ignore[attr-defined]
    assert "truncated at frame 3" in errors["s2"]
    assert STOPPED in errors["s1"]
    assert STOPPED in errors["m1"]
    assert fake.calls == ["init None", "submit", "submit", "submit", "cancel", "cancel", "shutdown"]
    # the fake ran every task at once: what the build did not collect is not published
    assert not (out / "points").exists() or not any((out / "points").iterdir())
    assert not list(out.rglob("*.tmp-*"))
    assert [path.name for path in (out / ".state").glob("*.json")] == ["_store.json"]  # no recording published


def test_references_that_select_nothing(tmp_path: Path) -> None:
    config = make_dataset(tmp_path / "data")
    raw = tmp_path / "data" / "raw"
    build_scene.write_scene(raw / "s2_clean.scene", frames=0, seed=3, dust_probability=0.0)
    # m1's reference has frames, but a range window that keeps none of their points: an empty map
    text = config.read_text(encoding="utf-8")
    text = text.replace('path = "raw/m1.scene"\n', 'path = "raw/m1.scene"\nmin_range_m = 0.3\nmax_range_m = 0.31\n')
    config.write_text(text, encoding="utf-8")
    result = build(config, tmp_path / "out", jobs=1)
    errors = {outcome.name: outcome.error for outcome in result.failed}  # type: ignore[attr-defined]
    assert set(errors) == {"s2", "m1"}
    assert f"{config}: recordings[1].reference.frames = ':' selects no frames: the recording has 0" in errors["s2"]
    assert "recording m1: the reference map is empty" in errors["m1"]


@pytest.mark.parametrize("damage", ["grown", "truncated", "missing"])
def test_a_damaged_point_file_is_rebuilt(tmp_path: Path, damage: str) -> None:
    config = make_dataset(tmp_path / "data")
    out = tmp_path / "out"
    assert build(config, out, jobs=1).ok  # type: ignore[attr-defined]
    before = tree_bytes(out)
    part = out / "points" / "recording=s2" / "part-00000.parquet"
    if damage == "grown":
        part.write_bytes(part.read_bytes() + b"\0")
    elif damage == "truncated":
        part.write_bytes(part.read_bytes()[:-100])
    else:
        part.unlink()
    result = build(config, out, jobs=1)
    assert result.ok  # type: ignore[attr-defined]
    assert [outcome.name for outcome in result.outcomes if not outcome.cached] == ["s2"]  # type: ignore[attr-defined]
    assert tree_bytes(out) == before


CLI_CONFIG = """
[dataset]
name = "cli"
version = "1.0.0"
license = "CC-BY-4.0"

[[subsets]]
name = "interior"
kind = "static"

[[recordings]]
subset = "interior"
name = "a"
path = "{ouster}/OS-0-32-U1_v2.2.0_1024x10.pcap"
reference = {{ frames = "0:1" }}

[[recordings]]
subset = "interior"
name = "c"
path = "raw/missing.pcap"
reference = {{ frames = "0:1" }}

[[recordings]]
subset = "interior"
name = "b"
path = "{ouster}/OS-0-128-U1_v2.3.0_1024x10.pcap"
reference = {{ frames = "0:1" }}
"""


def run_build(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exited:
        main(["build", *args])
    captured = capsys.readouterr()
    return int(exited.value.code or 0), captured.out, captured.err


def test_cli_build_options_and_exit_codes(
    tmp_path: Path, shared_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "dataset.toml"
    config.write_text(CLI_CONFIG.format(ouster=shared_data / "ouster"), encoding="utf-8")
    out = tmp_path / "out"
    code, stdout, stderr = run_build(capsys, str(config), "--out", str(out), "--jobs", "1")
    assert code == 1  # some built, one failed
    assert f"{out}: 2 recordings built, 0 up to date, 1 failed" in stdout
    assert "failed: c: " in stdout
    assert "missing.pcap" in stdout
    assert f"dustdata: error: {out}: recording c: " in stderr
    assert "missing.pcap: no such file or directory" in stderr
    assert sorted(set(read_frames(out).column("recording").to_pylist())) == ["a", "b"]
    good = tree_bytes(out)

    pooled = tmp_path / "pooled"
    code, stdout, _ = run_build(capsys, str(config), "--out", str(pooled), "--executor", "local", "--jobs", "2")
    assert code == 1
    assert "2 recordings built" in stdout
    assert tree_bytes(pooled) == good

    code, stdout, _ = run_build(capsys, str(config), "--out", str(out))
    assert code == 1
    assert "0 recordings built, 2 up to date, 1 failed" in stdout
    code, stdout, _ = run_build(capsys, str(config), "--out", str(out), "--force", "--jobs", "1")
    assert code == 1
    assert "2 recordings built, 0 up to date, 1 failed" in stdout
    assert tree_bytes(out) == good

    code, stdout, _ = run_build(capsys, str(config), "--out", str(out), "--force", "--fail-fast", "--jobs", "1")
    assert code == 1
    assert "1 recordings built, 0 up to date, 2 failed (1 kept from the previous build, stale)" in stdout
    assert f"failed: b: not built: the build {STOPPED} (kept the previous build, stale)" in stdout
    stale = json.loads((out / "manifest.json").read_text())
    assert [entry["name"] for entry in stale["recordings"] if entry.get("stale")] == ["b"]
    code, stdout, _ = run_build(capsys, str(config), "--out", str(out), "--keep-going", "--jobs", "1")
    assert code == 1
    assert "0 recordings built, 2 up to date, 1 failed" in stdout
    assert tree_bytes(out) == good  # b is up to date, no longer stale
