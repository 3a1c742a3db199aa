"""Moving reference maps are built once per build process for recordings that share them."""

from __future__ import annotations

import pickle
from typing import TYPE_CHECKING, Any

from test_build import build, tree_bytes

from dustdata.build import worker
from dustdata.build.references import ReferenceCache
from dustdata.dataset.config import load_config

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
    original = worker.MovingReference.build.__func__  # type: ignore[attr-defined]

    def counting(cls: Any, frames: Any, params: Any) -> Any:
        built.append(params.zeta_m)
        return original(cls, frames, params)

    monkeypatch.setattr(worker.MovingReference, "build", classmethod(counting))
    build(config, tmp_path / "one", jobs=1)
    assert built == [0.2, 0.3]  # m2 reuses m1's map; m3's parameters differ
    monkeypatch.undo()
    build(config, tmp_path / "pool", jobs=2)  # each worker builds its own: the bytes a fresh build gives
    assert tree_bytes(tmp_path / "one") == tree_bytes(tmp_path / "pool")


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
