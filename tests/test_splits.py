"""Split manifests: the search is optimal where brute force can tell, the lists leak nothing."""

from __future__ import annotations

import itertools
import json
import shutil
from dataclasses import replace
from pathlib import Path

import jsonschema
import numpy as np
import pyarrow.parquet as pq
import pytest

from dustdata.build.pipeline import split_dataset
from dustdata.cli import main
from dustdata.dataset.config import SPLIT_NAMES, load_config, shipped_schema
from dustdata.dataset.split_search import Units, search
from dustdata.dataset.splits import (
    DROPPED,
    DUST_CACHE,
    SplitPlan,
    check_leakage,
    compute_splits,
    read_assignment,
)
from dustdata.errors import ConfigError, SplitError, StoreError

import split_builds

TARGETS = [(60, 20, 20), (82, 9, 9), (46, 26, 28), (80, 20, 0), (50, 0, 50), (100, 0, 0)]


def oracle(frames, loss, follows, pinned, targets):
    """The best assignment by the definition (docs/splits.md), scored in plain Python, every one tried."""
    allowed = [split for split, share in enumerate(targets) if share > 0]
    free = [unit for unit, pin in enumerate(pinned) if pin < 0]
    best = None
    for choice in itertools.product(allowed, repeat=len(free)):  # in order: the first unit most significant
        row = list(pinned)
        for unit, split in zip(free, choice, strict=True):
            row[unit] = split
        kept = [0, 0, 0]
        dropped = 0
        for unit, split in enumerate(row):
            cut = follows[unit] and split != row[unit - 1]
            kept[split] += frames[unit] - (loss[unit] if cut else 0)
            dropped += loss[unit] if cut else 0
        total = sum(kept)
        empty = sum(1 for split in range(3) if targets[split] > 0 and kept[split] == 0)
        # exact rational arithmetic: |kept - target * total / 100| summed, plus twice the dropped
        cost = sum(abs(100 * kept[split] - targets[split] * total) for split in range(3)) + 200 * dropped
        if best is None or (empty, cost) < best[0]:
            best = ((empty, cost), row)
    assert best is not None
    return best


@pytest.mark.parametrize("seed", range(12))
def test_exact_search_is_the_brute_force_optimum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for case in range(25):
        count = int(rng.integers(1, 8))
        frames = rng.integers(1, 40, count).tolist()
        follows = (rng.random(count) < 0.5).tolist() if seed % 2 else [False] * count
        follows[0] = False
        loss = [int(min(rng.integers(0, 6), frames[unit])) if follows[unit] else 0 for unit in range(count)]
        pinned = [int(rng.integers(0, 3)) if rng.random() < 0.15 else -1 for _ in range(count)]
        targets = TARGETS[(seed + case) % len(TARGETS)]
        units = Units(
            np.asarray(frames, dtype=np.int64),
            np.asarray(loss, dtype=np.int64),
            np.asarray(follows, dtype=np.bool_),
            np.asarray(pinned, dtype=np.int64),
        )
        (empty, cost), row = oracle(frames, loss, follows, pinned, targets)
        found = search(units, targets)
        assert found.exact
        assert found.splits.tolist() == row  # same optimum, same tie-break
        assert (found.empty, found.cost) == (empty, cost * 1_000_000)
        heuristic = search(units, targets, exact_assignments=0)
        assert not heuristic.exact
        assert (heuristic.empty, heuristic.cost) >= (found.empty, found.cost)
        assert all(heuristic.splits[unit] == pin for unit, pin in enumerate(pinned) if pin >= 0)


def test_every_split_with_a_target_gets_a_recording_when_there_are_enough() -> None:
    # one huge recording and small ones: the L1 optimum alone would leave val and test empty
    units = Units.whole([1000, 1, 1, 1])
    found = search(units, (98, 1, 1))
    assert found.empty == 0
    assert sorted(set(found.splits.tolist())) == [0, 1, 2]
    assert found.splits[0] == 0
    two = search(Units.whole([50, 40]), (80, 10, 10))
    assert two.empty == 1  # two recordings, three splits: one stays empty
    assert sorted(two.splits.tolist()) == [0, 1]


def test_search_beyond_the_exact_limit_is_deterministic_and_close() -> None:
    rng = np.random.default_rng(7)
    frames = rng.integers(100, 800, 40).tolist()
    first = search(Units.whole(frames), (46, 26, 28))
    again = search(Units.whole(frames), (46, 26, 28))
    assert not first.exact
    assert first.splits.tolist() == again.splits.tolist()
    assert first.empty == 0
    assert first.deviation <= 0.005 * sum(frames)  # within half a percent of the target


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("splits")
    config = split_builds.make_scenes(root)
    out = root / "out"
    assert split_builds.build(config, out).ok
    return out


def _lists(out: Path) -> dict[str, list[str]]:
    return {split: (out / "splits" / "hall" / f"{split}.txt").read_text().splitlines() for split in SPLIT_NAMES}


def test_build_writes_lists_and_manifest_that_agree_with_the_store(built: Path) -> None:
    lists = _lists(built)
    document = json.loads((built / "splits" / "splits.json").read_text())
    jsonschema.Draft202012Validator(shipped_schema("splits.schema.json")).validate(document)
    frames = pq.read_table(built / "frames.parquet").to_pylist()
    by_key = {(row["recording"], int(json.loads(row["attrs"])["source_frame"])): row for row in frames}
    hall = next(subset for subset in document["subsets"] if subset["name"] == "hall")
    assert document["unsplit"] == ["spare"]
    assert not (built / "splits" / "spare").exists()
    assert hall["search"] == "exact"
    listed = [line for split in SPLIT_NAMES for line in lists[split]]
    assert len(listed) == len(set(listed))  # no frame in two splits
    keys = {(line.rpartition("/")[0], int(line.rpartition("/")[2])) for line in listed}
    assert keys == {key for key in by_key if key[0].startswith("h")}  # every hall frame, nothing else
    for split in SPLIT_NAMES:
        entry = hall["splits"][split]
        rows = [by_key[line.rpartition("/")[0], int(line.rpartition("/")[2])] for line in lists[split]]
        recordings = sorted({row["recording"] for row in rows})
        assert entry["recordings"] == recordings
        assert entry["point_clouds"] == len(rows) > 0
        assert entry["points"] == sum(row["n_points"] for row in rows)
        assert entry["achieved_percent"] == round(100 * len(rows) / len(listed), 4)
        for recording in recordings:  # whole recordings
            assert all(key[0] != recording for other in SPLIT_NAMES if other != split for key in _keys(lists[other]))
    # what brute force over the six recordings gives
    per_recording = {name: frames - 2 for name, (frames, _) in split_builds.HALL.items()}
    names = sorted(per_recording)
    _, row = oracle([per_recording[name] for name in names], [0] * 6, [False] * 6, [-1] * 6, (60, 20, 20))
    assert {name: SPLIT_NAMES[split] for name, split in zip(names, row, strict=True)} == {
        name: next(split for split in SPLIT_NAMES if name in hall["splits"][split]["recordings"]) for name in names
    }


def _keys(lines: list[str]) -> list[tuple[str, int]]:
    return [(line.rpartition("/")[0], int(line.rpartition("/")[2])) for line in lines]


def test_dust_share_per_split_counts_the_points(built: Path) -> None:
    document = json.loads((built / "splits" / "splits.json").read_text())
    hall = document["subsets"][0]
    frames = pq.read_table(built / "frames.parquet").to_pylist()
    to_frame = {(row["recording"], int(json.loads(row["attrs"])["source_frame"])): row["frame"] for row in frames}
    for split in SPLIT_NAMES:
        dust = 0
        for name, source in _keys(_lists(built)[split]):
            part = pq.read_table(built / "points" / f"recording={name}", columns=["frame", "label"])
            frame = part.column("frame").to_numpy()
            dust += int(np.count_nonzero(part.column("label").to_numpy()[frame == to_frame[name, source]] == 1))
        assert hall["splits"][split]["dust_points"] == dust > 0


def test_split_takes_the_counts_a_build_hands_in_and_they_equal_a_recount(built: Path, tmp_path: Path) -> None:
    copy = tmp_path / "out"
    shutil.copytree(built, copy)
    cache = copy / "splits" / DUST_CACHE
    handed = json.loads(cache.read_text())["recordings"]  # the build wrote it from its workers' counts
    cache.unlink()
    plan = SplitPlan.from_config(load_config(built.parent / "dataset.toml"))
    assert compute_splits(copy, plan).index.dust_cache["recordings"] == handed  # counted in the point files
    cache.unlink(missing_ok=True)
    (copy / "points" / "recording=h1" / "part-00000.parquet").write_bytes(b"not parquet")
    frames = [row["frame"] for row in pq.read_table(copy / "frames.parquet").to_pylist() if row["recording"] == "h1"]
    counted = {"h1": (handed["h1"]["fingerprint"], dict.fromkeys(frames, 7))}
    index = compute_splits(copy, plan, counted).index  # the damaged point file is not read
    assert index.dust[index.rows("h1")].tolist() == [7] * len(frames)
    with pytest.raises(StoreError, match="recording=h1"):  # counts of another build of h1 are not taken
        compute_splits(copy, plan, {"h1": ("another build", dict.fromkeys(frames, 7))})


def test_rebuild_rewrites_no_list_and_split_command_reproduces_them(built: Path) -> None:
    before = {path: (path.stat().st_mtime_ns, path.read_bytes()) for path in (built / "splits").rglob("*.*")}
    config = built.parent / "dataset.toml"
    assert all(outcome.cached for outcome in split_builds.build(config, built).outcomes)
    main_exit = _run(["split", str(built)])
    assert main_exit == 0
    after = {path: (path.stat().st_mtime_ns, path.read_bytes()) for path in (built / "splits").rglob("*.*")}
    assert after == before


def _run(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as exited:
        main(argv)
    return int(exited.value.code or 0)


def test_pins_put_a_recording_where_the_config_says(built: Path, tmp_path: Path) -> None:
    config = load_config(built.parent / "dataset.toml")
    plan = SplitPlan.from_config(config)
    pinned = replace(plan, settings=replace(plan.settings, pins=(("h1", "test"), ("h6", "train"))))
    splits = compute_splits(built, pinned)
    for name, split in (("h1", 2), ("h6", 0)):
        rows = splits.index.rows(name)
        assert set(splits.split[rows].tolist()) == {split}


def test_segment_granularity_hits_the_target_with_a_guard(built: Path, tmp_path: Path) -> None:
    config = split_builds.make_scenes(tmp_path, '[splits]\ngranularity = "segment"\nsegment_s = 0.4\nguard_s = 0.15\n')
    out = tmp_path / "out"
    assert split_builds.build(config, out).ok
    document = json.loads((out / "splits" / "splits.json").read_text())
    jsonschema.Draft202012Validator(shipped_schema("splits.schema.json")).validate(document)
    hall = document["subsets"][0]
    assert hall["granularity"] == "segment"
    assert hall["dropped_point_clouds"] > 0
    frames = pq.read_table(out / "frames.parquet").to_pylist()
    times = {(row["recording"], int(json.loads(row["attrs"])["source_frame"])): row["t_start_ns"] for row in frames}
    split_of = {key: split for split in SPLIT_NAMES for key in _keys(_lists(out)[split])}
    by_recording: dict[str, list[tuple[int, str]]] = {}
    for key, split in split_of.items():
        by_recording.setdefault(key[0], []).append((times[key], split))
    for entries in by_recording.values():  # frames of one recording in two splits are guard_s apart
        for (time_a, split_a), (time_b, split_b) in itertools.combinations(entries, 2):
            if split_a != split_b:
                assert abs(time_a - time_b) >= 150_000_000
    recording_level = json.loads((_built_recording_level(tmp_path) / "splits" / "splits.json").read_text())
    error = sum(abs(hall["splits"][s]["achieved_percent"] - hall["splits"][s]["target_percent"]) for s in SPLIT_NAMES)
    coarse = recording_level["subsets"][0]["splits"]
    assert error <= sum(abs(coarse[s]["achieved_percent"] - coarse[s]["target_percent"]) for s in SPLIT_NAMES)
    assert {run["split"] for run in hall["segments"]} == set(SPLIT_NAMES)


def _built_recording_level(tmp_path: Path) -> Path:
    out = tmp_path / "out"
    _run(["split", str(out), "--granularity", "recording"])
    return out


def test_leakage_is_caught_loudly(built: Path, tmp_path: Path) -> None:
    splits = compute_splits(built, SplitPlan.from_config(load_config(built.parent / "dataset.toml")))
    rows = splits.index.rows("h1")
    leaking = splits.split.copy()
    leaking[rows[0]] = (leaking[rows[0]] + 1) % 3
    with pytest.raises(SplitError, match="recording h1 is in"):
        check_leakage(replace(splits, split=leaking))
    segment = replace(splits, settings=replace(splits.settings, granularity="segment", guard_s=0.15))
    with pytest.raises(SplitError, match=r"h1/2 \(.*\) and h1/3 \(.*\) are 0.100 s apart"):
        check_leakage(replace(segment, split=leaking))
    dropped = leaking.copy()
    dropped[rows[1]] = DROPPED  # a guard's gap between the two: no leak
    check_leakage(replace(segment, split=dropped))
    # the lists on disk: a frame listed twice is refused by the reader the exports use
    first = _lists(built)["train"][0]
    broken = tmp_path / "broken"
    shutil.copytree(built, broken)
    with (broken / "splits" / "hall" / "test.txt").open("a") as handle:
        handle.write(first + "\n")
    with pytest.raises(SplitError, match=r"split leak: .*test.txt:\d+: .* is also listed in .*train.txt:1"):
        read_assignment(broken)
    (broken / "splits" / "hall" / "test.txt").write_text("h1/frame-two\n")
    with pytest.raises(SplitError, match=r"test.txt:1: 'h1/frame-two' is not <recording>/<source frame>"):
        read_assignment(broken)


def test_split_config_errors_name_the_key(tmp_path: Path) -> None:
    cases = [
        ('[splits]\npin = { nobody = "test" }\n', "splits.pin.nobody: no recording named 'nobody'"),
        ('[splits]\npin = { s1 = "test" }\n', "splits.pin.s1: its subset 'spare' has no split target"),
        ("[splits]\nsegment_s = 1.0\nguard_s = 1.0\n", "splits.guard_s: 1 s is not below segment_s 1 s"),
        ('[splits]\ngranularity = "frame"\n', "splits.granularity"),
        ('[splits]\npin = { h1 = "holdout" }\n', "splits.pin.h1"),
        ('[exports]\nformats = ["ply"]\n', "exports.formats[0]"),
        ("[exports.parquet]\nshard_points = 0\n", "exports.parquet.shard_points"),
    ]
    for extra, expected in cases:
        path = split_builds.make_scenes(tmp_path, extra)
        with pytest.raises(ConfigError, match=expected.replace("[", r"\[").replace(".", r"\.")):
            load_config(path)


def test_split_command_errors(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(["split", str(tmp_path)]) == 2
    assert "not a build folder" in capsys.readouterr().err
    assert _run(["split", str(built), "--segment-s", "0.1", "--guard-s", "0.5"]) == 2
    assert "guard_s 0.5 s is not below segment_s 0.1 s" in capsys.readouterr().err
    with pytest.raises(SplitError, match="cannot read the split settings"):
        SplitPlan.from_splits_file(tmp_path)
    assert split_dataset(built).subsets[0].name == "hall"
