"""Read rate of BagSource on generated ouster-style bags, next to AnyReader's raw read rate (the ceiling).

Usage: python benchmarks/rosbag.py [--frames 100] [--rows 32] [--columns 1024] [--storage rosbag1 mcap sqlite3]

Each bag holds organized 48-byte-point clouds on /ouster/points and /ouster/points2 (dual
return, same stamps) plus 50 Hz odometry and a static transform. "raw" iterates the
same messages with AnyReader without deserializing them; "BagSource" decodes, pairs
echoes, drops invalid points and interpolates poses. Target: at least half the ceiling.
BagSource reads the storages with its own readers (dustdata.formats.ros.bag_read: no
per-message copies, reused buffers, sqlite3 memory-mapped); "its own reads alone" is
the rate of those reads without decoding, to tell reading gains from decoding costs.
Best of --repeat runs each.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from dustdata.formats.ros.bag_read import fast_messages, map_sqlite, open_reader
from dustdata.formats.ros.bag_write import open_bag, ouster_points
from dustdata.sources.rosbag.source import BagSource

T0 = 1_700_000_000_000_000_000
SWEEP_NS = 100_000_000


def write_bag(path: Path, storage: str, frames: int, rows: int, columns: int) -> None:
    rng = np.random.default_rng(0)
    azimuth = 2 * np.pi * (1 - np.arange(columns) / columns)
    elevation = np.deg2rad(np.linspace(45, -45, rows))
    distance = rng.uniform(1, 40, size=(rows, columns))
    x = (distance * np.cos(elevation)[:, None] * np.cos(azimuth)[None]).astype(np.float32)
    y = (distance * np.cos(elevation)[:, None] * np.sin(azimuth)[None]).astype(np.float32)
    z = (distance * np.sin(elevation)[:, None]).astype(np.float32)
    t = np.broadcast_to(np.arange(columns, dtype=np.uint32)[None] * (SWEEP_NS // columns), (rows, columns))
    first = ouster_points(x, y, z, t=t, intensity=rng.uniform(0, 1000, (rows, columns)))
    invalid = rng.random((rows, columns)) < 0.1
    first["x"][invalid] = np.nan
    second = first.copy()
    second["x"][rng.random((rows, columns)) < 0.7] = np.nan
    with open_bag(path, storage) as bag:  # type: ignore[arg-type]
        bag.write_tf(T0, "base_link", "os_sensor", [0.1, 0, 0.4], [0, 0, 0, 1], static=True)
        odometry_times = np.arange(T0, T0 + (frames + 2) * SWEEP_NS, 20_000_000)
        next_odometry = 0
        for index in range(frames):
            stamp = T0 + SWEEP_NS // 2 + index * SWEEP_NS
            while next_odometry < len(odometry_times) and odometry_times[next_odometry] <= stamp + SWEEP_NS:
                when = int(odometry_times[next_odometry])
                tau = (when - T0) / 1e9
                half = 0.25 * tau
                bag.write_odometry("/odom", when, [tau, 0.5 * tau, 0], [0, 0, np.sin(half), np.cos(half)])
                next_odometry += 1
            bag.write_cloud("/ouster/points", stamp, first, receive_ns=stamp + SWEEP_NS + 1_000_000)
            bag.write_cloud("/ouster/points2", stamp, second, receive_ns=stamp + SWEEP_NS + 2_000_000)
        while next_odometry < len(odometry_times):
            when = int(odometry_times[next_odometry])
            tau = (when - T0) / 1e9
            bag.write_odometry("/odom", when, [tau, 0.5 * tau, 0], [0, 0, np.sin(0.25 * tau), np.cos(0.25 * tau)])
            next_odometry += 1


def raw_rate(path: Path) -> tuple[float, int, int]:
    """Seconds, messages and bytes of iterating the cloud topics without deserializing."""
    paths = sorted(path.glob("*.bag")) if path.is_dir() and not (path / "metadata.yaml").exists() else [path]
    start = time.perf_counter()
    count = size = 0
    with open_reader(paths, str(path)) as reader:
        connections = [c for c in reader.connections if c.topic in {"/ouster/points", "/ouster/points2"}]
        for _, _, raw in reader.messages(connections=connections):
            count += 1
            size += len(raw)
    return time.perf_counter() - start, count, size


def fast_rate(path: Path) -> float:
    """Seconds of iterating the same messages with BagSource's own storage reads (no decoding)."""
    paths = sorted(path.glob("*.bag")) if path.is_dir() and not (path / "metadata.yaml").exists() else [path]
    start = time.perf_counter()
    with open_reader(paths, str(path)) as reader:
        map_sqlite(reader)
        connections = [c for c in reader.connections if c.topic in {"/ouster/points", "/ouster/points2"}]
        fast = fast_messages(reader, connections)
        for _ in reader.messages(connections=connections) if fast is None else fast:
            pass
    return time.perf_counter() - start


def source_rate(path: Path) -> tuple[float, int, int, float]:
    """Seconds, frames and points of BagSource.frames (open included), and the seconds of opening."""
    start = time.perf_counter()
    source = BagSource(path)
    opened = time.perf_counter() - start
    frames = points = 0
    for frame in source.frames("bench"):
        frames += 1
        points += frame.n_points
    return time.perf_counter() - start, frames, points, opened


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--rows", type=int, default=32)
    parser.add_argument("--columns", type=int, default=1024)
    parser.add_argument("--storage", nargs="+", default=["rosbag1", "mcap", "sqlite3"])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    print(f"{args.frames} frames of {args.rows}x{args.columns} dual return (48-byte points)")
    with tempfile.TemporaryDirectory() as scratch:
        for storage in args.storage:
            path = Path(scratch) / (f"bench_{storage}.bag" if storage == "rosbag1" else f"bench_{storage}")
            write_bag(path, storage, args.frames, args.rows, args.columns)
            raw_s, messages, size = min(raw_rate(path) for _ in range(args.repeat))
            src_s, frames, points, open_s = min(source_rate(path) for _ in range(args.repeat))
            own_s = min(fast_rate(path) for _ in range(args.repeat))
            raw_frames = messages / 2 / raw_s
            print(
                f"{storage:8s} raw AnyReader: {raw_frames:8.1f} frames/s ({size / raw_s / 1e6:7.0f} MB/s)   "
                f"BagSource: {frames / src_s:8.1f} frames/s, {points / src_s / 1e6:6.2f} M points/s   "
                f"= {frames / src_s / raw_frames:.0%} of the ceiling (opening + odometry {open_s:.3f} s; "
                f"its own reads alone {messages / 2 / own_s:.0f} frames/s)"
            )


if __name__ == "__main__":
    main()
