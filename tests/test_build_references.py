"""Moving reference maps are built once per build for recordings that share them (in one process or a pool)."""

from __future__ import annotations

import pickle
import threading
from typing import TYPE_CHECKING, Any

from test_build import build, tree_bytes

from dustdata.build import STATE_DIR, pipeline, worker
from dustdata.build.references import ReferenceCache, shared_model
from dustdata.dataset.config import load_config
from dustdata.steps.prelabel import moving as moving_labels

import build_scene

if TYPE_CHECKING:
    from pathlib import Path

    import pytest

CONFIG = """
[dataset]
name = "shared"
version = "1.0.0"
license = "CC-BY-4.0"

[defaults]
min_range_m = 0.3
max_range_m = 50.0

[[subsets]]
name = "yard"
kind = "moving"

[[recordings]]
subset = "yard"
name = "m1"
path = "raw/m1.scene"
reference = { path = "raw/clean.scene" }

[[recordings]]
subset = "yard"
name = "m2"
path = "raw/m2.scene"
reference = { path = "raw/clean.scene" }

[[recordings]]
subset = "yard"
name = "m3"
path = "raw/m3.scene"
reference = { path = "raw/clean.scene" }
prelabel = { zeta_m = 0.3 }
"""


def _dataset(root: Path) -> Path:
    raw = root / "raw"
    raw.mkdir(parents=True)
    for seed, name in enumerate(("m1", "m2", "m3"), start=1):
        build_scene.write_scene(raw / f"{name}.scene", frames=6, seed=seed, speed_m_s=0.5)
    build_scene.write_scene(raw / "clean.scene", frames=8, seed=7, speed_m_s=0.5, dust_probability=0.0)
    config = root / "dataset.toml"
    config.write_text(CONFIG, encoding="utf-8")
    return config


def test_shared_reference_is_built_once_per_key_and_gives_the_same_bytes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _dataset(tmp_path / "data")
    built: list[float] = []
    original = moving_labels.MovingReference.build.__func__  # type: ignore[attr-defined]

    def counting(cls: Any, frames: Any, params: Any) -> Any:
        built.append(params.zeta_m)
        return original(cls, frames, params)

    monkeypatch.setattr(moving_labels.MovingReference, "build", classmethod(counting))
    build(config, tmp_path / "one", jobs=1)
    assert built == [0.2, 0.3]  # m2 reuses m1's map; m3's parameters differ
    monkeypatch.undo()
    build(config, tmp_path / "pool", jobs=2)  # the workers share the map through the build's folder
    assert tree_bytes(tmp_path / "one") == tree_bytes(tmp_path / "pool")
    assert not list((tmp_path / "pool" / STATE_DIR).glob(".references*"))  # removed when the build ends


def test_changed_reference_file_is_not_reused(tmp_path: Path) -> None:
    config = _dataset(tmp_path / "data")
    cache = ReferenceCache()
    build(config, tmp_path / "first", jobs=1)
    recording = next(item for item in load_config(config).recordings if item.name == "m1")
    sources = worker._Sources.open(recording, build_scene.open_scene)
    key = worker._reference_key(recording, sources)
    build_scene.write_scene(tmp_path / "data/raw/clean.scene", frames=8, seed=8, speed_m_s=0.5, dust_probability=0.0)
    changed = worker._reference_key(recording, sources)
    assert key is not None
    assert changed is not None
    assert key != changed
    cache.put(key, object())
    assert cache.get(changed) is None


def test_cache_keeps_the_latest_and_pickles_empty() -> None:
    cache = ReferenceCache()
    models = [object() for _ in range(3)]
    for index, model in enumerate(models):
        cache.put(str(index), model)
    assert cache.get("0") is None
    assert cache.get("2") is models[2]
    assert len(cache) == 2
    assert len(pickle.loads(pickle.dumps(cache))) == 0


def test_get_or_build_keeps_by_key_and_builds_unkeyed_each_time() -> None:
    cache = ReferenceCache()
    builds: list[int] = []

    def build() -> list[int]:
        builds.append(len(builds))
        return [len(builds)]

    first = cache.get_or_build("a", build, list)
    assert cache.get_or_build("a", build, list) is first
    assert cache.get_or_build(None, build, list) is not cache.get_or_build(None, build, list)
    cache.put("b", object())  # a model of another kind under the key is not returned as this kind
    assert isinstance(cache.get_or_build("b", build, list), list)
    assert len(builds) == 4


def test_pool_tasks_share_a_reference_and_no_worker_starts_by_waiting_for_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _dataset(tmp_path / "data")
    # m2 is the biggest recording, but it loads the map m1 builds; m3's parameters differ: its map is its own
    sizes = {"m1": 10, "m2": 50, "m3": 10}

    def input_bytes(recording: Any, *, with_reference: bool = True) -> int:
        return sizes[recording.name] + (20 if with_reference else 0)

    monkeypatch.setattr(pipeline, "_input_bytes", input_bytes)
    tasks = [worker.RecordingTask(recording, tmp_path / "out") for recording in load_config(config).recordings]
    folder = tmp_path / "shared"
    scheduled = pipeline._scheduled(tasks, folder, 2)
    assert [task.recording.name for task in scheduled] == ["m1", "m3", "m2"]
    assert [task.reference_folder for task in scheduled] == [folder, None, folder]
    assert folder.is_dir()
    one_worker = pipeline._scheduled(tasks, tmp_path / "one", 1)
    assert [task.recording.name for task in one_worker] == ["m1", "m2", "m3"]  # then biggest first
    single = pipeline._scheduled(tasks[1:2], tmp_path / "unused", 2)
    assert single[0].reference_folder is None  # nobody else uses its reference
    assert not (tmp_path / "unused").exists()


def test_shared_model_is_built_once_while_others_wait(tmp_path: Path) -> None:
    building, release = threading.Event(), threading.Event()
    builds: list[str] = []

    def slow_build() -> list[int]:
        builds.append(threading.current_thread().name)
        building.set()
        release.wait(timeout=10)
        return [1, 2, 3]

    results: dict[str, list[int]] = {}

    def run(name: str) -> None:
        results[name] = ReferenceCache().get_or_build("key", slow_build, list, tmp_path)  # a cache per "process"

    first = threading.Thread(target=run, args=("first",), name="first")
    first.start()
    assert building.wait(timeout=10)
    second = threading.Thread(target=run, args=("second",), name="second")
    second.start()
    second.join(timeout=0.3)
    assert second.is_alive()  # waits for the builder's lock instead of building too
    release.set()
    first.join(timeout=10)
    second.join(timeout=10)
    assert builds == ["first"]
    assert results == {"first": [1, 2, 3], "second": [1, 2, 3]}
    assert not list(tmp_path.glob(".*tmp*"))  # written under a temporary name, renamed


def test_shared_model_builds_here_when_the_folder_cannot_be_used(tmp_path: Path) -> None:
    builds: list[int] = []

    def build_model() -> list[int]:
        builds.append(1)
        return [len(builds)]

    gone = tmp_path / "gone"
    assert shared_model(gone, "key", build_model, list) == [1]
    assert shared_model(gone, "key", build_model, list) == [2]
    (tmp_path / "other").mkdir()
    shared_model(tmp_path / "other", "key", lambda: {"a": 1}, dict)
    assert shared_model(tmp_path / "other", "key", build_model, list) == [3]  # another kind stored: built
