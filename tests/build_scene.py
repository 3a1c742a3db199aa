"""A synthetic scene source for build tests: a box room, a pillar and a dust blob.

A ``.scene`` file is a JSON spec; :class:`SceneSource` turns it into Frames
the way a real source would (both echoes, range > 0, label 255), and
:func:`write_truth` writes the matching ground truth keyed by
(recording, frame, ring, column, echo). The generator is seeded per frame, so
the same spec always gives the same frames.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.errors import CaptureError
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, Frame, make_points

ROOM_LO = np.array([-6.0, -4.0, -1.5])
ROOM_HI = np.array([14.0, 4.0, 2.5])
PILLAR_LO = np.array([2.0, 1.0, -1.5])
PILLAR_HI = np.array([2.6, 1.6, 2.5])

DEFAULT_SPEC: dict[str, Any] = {
    "kind": "static",
    "frames": 12,
    "seed": 1,
    "dust_from": 0,
    "dust_probability": 0.5,
    "dust_center": [-2.5, 1.5, 0.3],
    "dust_radius": 1.0,
    "rings": 16,
    "columns": 256,
    "speed_m_s": 0.0,
    "delay_s": 0.0,
    "fail_at": None,
}


def write_scene(path: Path, **spec: Any) -> Path:
    """Write a scene spec (defaults filled in)."""
    full = {**DEFAULT_SPEC, **spec}
    path.write_text(json.dumps(full, sort_keys=True), encoding="utf-8")
    return path


def _slab(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - origin) / dirs
        t2 = (hi - origin) / dirs
    return np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)


def directions(rings: int, columns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ray directions of every (ring, column), ring 0 on top."""
    elevation = np.deg2rad(np.linspace(20.0, -20.0, rings))
    azimuth = 2 * np.pi * np.arange(columns) / columns
    ring, column = np.meshgrid(np.arange(rings), np.arange(columns), indexing="ij")
    el, az = elevation[ring.ravel()], azimuth[column.ravel()]
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    return dirs, ring.ravel(), column.ravel()


def sweep(spec: dict[str, Any], index: int) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Point columns, truth labels and the 4x4 pose of frame ``index``."""
    rng = np.random.default_rng([spec["seed"], index])
    dirs, ring, column = directions(spec["rings"], spec["columns"])
    origin = np.array([spec["speed_m_s"] * 0.1 * index, 0.0, 0.0])
    _, wall = _slab(origin, dirs, ROOM_LO, ROOM_HI)
    near, far = _slab(origin, dirs, PILLAR_LO, PILLAR_HI)
    pillar = np.where((far >= near) & (near > 0), near, np.inf)
    surface = np.minimum(wall, pillar) + rng.normal(0.0, 0.005, len(dirs))
    center = np.asarray(spec["dust_center"], dtype=float)
    offset = origin - center
    b = dirs @ offset
    disc = b * b - (offset @ offset - spec["dust_radius"] ** 2)
    root = np.sqrt(np.maximum(disc, 0.0))
    enter, leave = np.maximum(-b - root, 0.3), -b + root
    crosses = (disc > 0) & (leave > enter) & (leave < surface - 0.5)
    dusty = index >= spec["dust_from"]
    is_dust = crosses & dusty & (rng.random(len(dirs)) < spec["dust_probability"])
    dust_range = enter + rng.random(len(dirs)) * (leave - enter)
    repeat = ~is_dust & (rng.random(len(dirs)) < 0.3)

    first_range = np.where(is_dust, dust_range, surface)
    second = is_dust | repeat
    second_range = np.where(is_dust, surface, surface + rng.normal(0.0, 0.002, len(dirs)))
    ranges = np.concatenate([first_range, second_range[second]])
    all_dirs = np.concatenate([dirs, dirs[second]])
    echo = np.concatenate([np.zeros(len(dirs)), np.ones(int(second.sum()))])
    truth = np.concatenate([np.where(is_dust, LABEL_DUST, LABEL_NONDUST), np.full(int(second.sum()), LABEL_NONDUST)])
    xyz = all_dirs * ranges[:, np.newaxis]
    t_ns = index * 100_000_000 + np.concatenate([column, column[second]]) * 1000
    points = make_points(
        len(ranges),
        ring=np.concatenate([ring, ring[second]]),
        column=np.concatenate([column, column[second]]),
        echo=echo,
        t_ns=t_ns,
        x=xyz[:, 0],
        y=xyz[:, 1],
        z=xyz[:, 2],
        range_mm=np.rint(ranges * 1000),
        intensity=np.full(len(ranges), 100.0),
    )
    pose = np.eye(4)
    pose[:3, 3] = origin
    return points, truth.astype(np.uint8), pose


class SceneSource:
    """Frames of a ``.scene`` spec, like a real source yields them."""

    def __init__(self, path: Path, *, meta: Path | None = None, **options: Any) -> None:
        self.path = Path(path)
        try:
            self.spec = {**DEFAULT_SPEC, **json.loads(self.path.read_text(encoding="utf-8"))}
        except (OSError, ValueError) as error:
            raise CaptureError(f"{self.path}: not a scene spec: {error}") from error

    def frames(self, recording: str, *, keep_partial: bool = False) -> Any:
        for index in range(self.spec["frames"]):
            if self.spec["fail_at"] is not None and index >= self.spec["fail_at"]:
                raise CaptureError(f"{self.path}: truncated at frame {index}")
            if self.spec["delay_s"]:
                time.sleep(self.spec["delay_s"])
            points, _, pose = sweep(self.spec, index)
            yield Frame(
                recording=recording,
                frame=index,
                frame_id=index,
                t_start_ns=index * 100_000_000,
                t_end_ns=index * 100_000_000 + 99_000_000,
                points=points,
                pose=pose,
            )

    def describe(self) -> str:
        return f"scene {self.path}"

    def input_files(self) -> list[Path]:
        return [self.path]

    def progress_fraction(self) -> float | None:
        return None


def open_scene(path: Path, *, meta: Path | None = None, **options: Any) -> SceneSource:
    """The opener build tests hand to ``build_dataset``."""
    return SceneSource(path, meta=meta, **options)


def write_truth(path: Path, scenes: dict[str, Path]) -> Path:
    """Ground truth of several recordings (name -> scene file) in one Parquet file."""
    parts = []
    for name, scene in sorted(scenes.items()):
        spec = SceneSource(scene).spec
        for index in range(spec["frames"]):
            points, truth, _ = sweep(spec, index)
            parts.append(
                pa.table(
                    {
                        "recording": pa.array([name] * len(truth)),
                        "frame": pa.array(np.full(len(truth), index, dtype=np.uint32)),
                        "ring": pa.array(points["ring"]),
                        "column": pa.array(points["column"]),
                        "echo": pa.array(points["echo"]),
                        "label": pa.array(truth),
                    }
                )
            )
    pq.write_table(pa.concat_tables(parts), path, row_group_size=1 << 18)
    return path
