"""Small builds made by hand for the export tests, and split lists written by hand.

A hand-made build has exactly the frames a test needs: unlabeled points, a class
with one point in a frame, a frame with no labeled point, an empty frame, varied
intensities, a sliced recording (source frames 10..) and a moving one, and a subset
without recordings. It is a store (``frames.parquet``, ``points/``) plus the
``manifest.json`` fields the exports read.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dustdata.dataset.store import write_frames, write_recording
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, Frame, make_points

SUBSETS = ("inside", "outside", "nothing")
EDGE_POINTS = [[0.0004, -0.0004, 0.0005], [-0.0006, 12.3455, -0.0], [1e3, -2e2, 0.001], [-7, 7, 0]]


def _frame(recording: str, index: int, n_points: int, labels: np.ndarray, seed: int, **meta: object) -> Frame:
    rng = np.random.default_rng([seed, index])
    xyz = rng.normal(0.0, 8.0, (n_points, 3))
    if n_points >= len(EDGE_POINTS):
        xyz[: len(EDGE_POINTS)] = EDGE_POINTS  # rounding edges: ties, tiny negatives, large values
    points = make_points(
        n_points,
        x=xyz[:, 0],
        y=xyz[:, 1],
        z=xyz[:, 2],
        intensity=rng.lognormal(4.0, 1.0, n_points),
        reflectivity=rng.integers(0, 255, n_points),
        ring=rng.integers(0, 64, n_points),
        column=np.arange(n_points) % 1024,
        label=labels,
    )
    pose = np.eye(4)
    pose[:3, 3] = meta.pop("translation", (0.0, 0.0, 0.0))
    yaw = float(meta.pop("yaw", 0.0))
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    return Frame(
        recording=recording,
        frame=index,
        frame_id=index,
        t_start_ns=1_000_000_000 + index * 100_000_000 + 7,
        t_end_ns=1_000_000_000 + index * 100_000_000 + 99_000_000,
        points=points,
        pose=pose,
        attrs={str(key): str(value) for key, value in meta.items()},
    )


def _labels(rng: np.random.Generator, n_points: int, dust: float = 0.2, unlabeled: float = 0.1) -> np.ndarray:
    draw = rng.random(n_points)
    labels = np.full(n_points, LABEL_NONDUST, dtype=np.uint8)
    labels[draw < dust] = LABEL_DUST
    labels[draw > 1 - unlabeled] = LABEL_UNLABELED
    return labels


def hand_frames() -> dict[str, list[Frame]]:
    """The frames of the hand-made build, per recording."""
    rng = np.random.default_rng(42)
    alpha = [
        _frame("alpha", 0, 300, _labels(rng, 300), 1),
        _frame("alpha", 1, 200, np.array([LABEL_DUST] + [LABEL_NONDUST] * 199, dtype=np.uint8), 1),
        _frame("alpha", 2, 50, np.full(50, LABEL_UNLABELED, dtype=np.uint8), 1),
        _frame("alpha", 3, 0, np.zeros(0, dtype=np.uint8), 1),
        _frame("alpha", 4, 120, _labels(rng, 120, dust=0.5, unlabeled=0.0), 1),
    ]
    beta = [
        _frame(
            "beta",
            index,
            150 + index,
            _labels(rng, 150 + index),
            2,
            source_frame=10 + index,
            translation=(0.5 * index, 0.1 * index, 0.0),
            yaw=0.05 * index,
        )
        for index in range(6)
    ]
    gamma = [_frame("gamma", index, 80, _labels(rng, 80, unlabeled=0.0), 3) for index in range(3)]
    return {"alpha": alpha, "beta": beta, "gamma": gamma}


MEMBERS = {"alpha": "inside", "gamma": "inside", "beta": "outside"}


def make_hand_build(
    root: Path, frames: dict[str, list[Frame]] | None = None, members: dict[str, str] | None = None
) -> Path:
    """Write the hand-made build into ``root`` and return it (``members``: recording -> subset)."""
    frames = hand_frames() if frames is None else frames
    members = MEMBERS if members is None else members
    root.mkdir(parents=True)
    (root / "points").mkdir()
    rows = []
    for name, recording_frames in frames.items():
        rows.extend(write_recording(root, name, recording_frames))
    write_frames(root, rows)
    manifest = {
        "format": "dustdata-build/1",
        "subsets": [{"name": name, "kind": "static"} for name in SUBSETS],
        "recordings": [{"name": name, "subset": members[name]} for name in sorted(frames)],
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    return root


def write_split_lists(build: Path, lists: dict[str, dict[str, list[str]]]) -> None:
    """``splits/<subset>/<split>.txt`` from lines given per subset and split (missing splits empty)."""
    for subset, by_split in lists.items():
        folder = build / "splits" / subset
        folder.mkdir(parents=True, exist_ok=True)
        for split in ("train", "val", "test"):
            lines = by_split.get(split, [])
            (folder / f"{split}.txt").write_text("".join(f"{line}\n" for line in lines), encoding="utf-8")


#: Split lists of the hand-made build: beta's frames in runs (source frame 13 in none, like a guard gap).
HAND_SPLITS = {
    "inside": {
        "train": ["alpha/0", "alpha/1", "alpha/2", "alpha/3", "alpha/4"],
        "test": ["gamma/2", "gamma/0", "gamma/1"],
    },
    "outside": {"train": ["beta/10", "beta/11"], "val": ["beta/12"], "test": ["beta/14", "beta/15"]},
}
