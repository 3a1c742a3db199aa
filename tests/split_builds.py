"""Small synthetic builds for the split, stats and export tests (scene sources, no raw files).

``hall``: six static recordings of different lengths with a split target; ``spare``: one
recording of a subset without a target. Frames are 0.1 s apart, so a 12-frame recording
is 1.2 s long.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dustdata.build.pipeline import build_dataset
from dustdata.views.exports import EXPORTERS

import build_scene

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.build.result import BuildResult

#: recording -> frames (two of them the dust-free reference) and scene seed.
HALL = {"h1": (14, 11), "h2": (10, 12), "h3": (9, 13), "h4": (8, 14), "h5": (12, 15), "h6": (7, 16)}

CONFIG_HEAD = """
[dataset]
name = "split-test"
version = "1.0.0"
license = "CC-BY-4.0"

[[subsets]]
name = "hall"
kind = "static"
split = [60, 20, 20]

[[subsets]]
name = "spare"
kind = "static"
"""

RECORDING = """
[[recordings]]
subset = "{subset}"
name = "{name}"
path = "raw/{name}.scene"
reference = {{ frames = "0:2" }}
frames = "2:"
"""


def config_text(extra: str = "") -> str:
    """The config of :func:`make_scenes`, with ``extra`` TOML appended (``[splits]``, ``[exports]``)."""
    recordings = [RECORDING.format(subset="hall", name=name) for name in HALL]
    recordings.append(RECORDING.format(subset="spare", name="s1"))
    return CONFIG_HEAD + "".join(recordings) + extra


def make_scenes(root: Path, extra: str = "") -> Path:
    """Write the scene files and the config; return the config's path."""
    raw = root / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    for name, (frames, seed) in {**HALL, "s1": (6, 17)}.items():
        build_scene.write_scene(raw / f"{name}.scene", frames=frames, seed=seed, dust_from=2, rings=8, columns=64)
    path = root / "dataset.toml"
    path.write_text(config_text(extra), encoding="utf-8")
    return path


def build(config: Path, out: Path, **options: object) -> BuildResult:
    """``dustdata build`` with the scene opener and the real export writers."""
    return build_dataset(config, out, jobs=1, opener=build_scene.open_scene, exporters=EXPORTERS, **options)  # type: ignore[arg-type]
