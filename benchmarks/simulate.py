"""Simulator speed: one sweep per sensor configuration, packet encoding, and whole presets.

Prints (asserts nothing):
- milliseconds per simulated sweep (best of N) for OS0-32 1024x10 dual (the
  issue's target: well under 100 ms), 512x10, OS0-128 512x10 and 1024x10, for
  a static sensor (static scene traced once) and a moving one (traced per sweep);
- milliseconds to encode one sweep into lidar packets;
- wall seconds of ``simulate`` for ``uchile-mini`` (target <= ~60 s) and,
  with ``--full-scale``, for ``uchile-full-scale`` at ``--scale``.

Usage: .venv/bin/python benchmarks/simulate.py [--repeat 10] [--full-scale] [--scale 0.1]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dustdata.formats.ouster.encode import encode_sweep
from dustdata.simulate.dust import Release, make_puffs, puffs_at
from dustdata.simulate.scenes import lab_room
from dustdata.simulate.sensor import make_sensor
from dustdata.simulate.sweep import Conditions, profile_fields, rays_in_world, simulate_returns, static_view, to_sweep
from dustdata.simulate.writer import simulate

if TYPE_CHECKING:
    from collections.abc import Callable

DUAL = "RNG19_RFL8_SIG16_NIR16_DUAL"


def best_ms(action: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        action()
        times.append(time.perf_counter() - started)
    return 1000.0 * min(times)


def sweep_figures(beams: int, mode: str, repeat: int) -> None:
    sensor = make_sensor(beams, mode, DUAL)
    scene = lab_room()
    rng = np.random.default_rng(0)
    puffs = puffs_at(make_puffs([Release((2.2, 0.2, 1.0), 0.0, 3.0, 30.0)], scene, rng), 3.0)
    origin, direction = rays_in_world(sensor, np.eye(3), np.asarray(scene.sensor_position))
    ghosts = rng.uniform(size=len(origin))
    boxes = scene.static_boxes()
    view = static_view(boxes, origin, direction, ghosts)
    conditions = Conditions(view, scene.movers_at(0.0), puffs, scene.ambient, sensor.echoes)
    timestamps = np.arange(sensor.columns, dtype=np.int64) * 1000

    def static_sweep() -> None:
        to_sweep(sensor, simulate_returns(origin, direction, conditions, rng), 0, 0, timestamps)

    def moving_sweep() -> None:
        moved = Conditions(static_view(boxes, origin, direction, ghosts), conditions.movers, puffs, 40.0, 2)
        to_sweep(sensor, simulate_returns(origin, direction, moved, rng), 0, 0, timestamps)

    sweep = to_sweep(sensor, simulate_returns(origin, direction, conditions, rng), 0, 0, timestamps)
    fields = profile_fields(sensor.info, sweep)
    dust = int((sweep.label == 1).sum()) / max(int((sweep.range_mm > 0).sum()), 1)
    print(
        f"OS0-{beams:<3d} {mode:7s} dual: static sweep {best_ms(static_sweep, repeat):6.1f} ms, "
        f"moving sweep {best_ms(moving_sweep, repeat):6.1f} ms, "
        f"encode {best_ms(lambda: encode_sweep(sensor.info, fields, timestamps, 0), repeat):5.1f} ms "
        f"({len(puffs.mass)} puffs, {dust:.1%} dust)"
    )


def preset_figures(preset: str, scale: float) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        started = time.perf_counter()
        report = simulate(Path(scratch) / "sim", preset=preset, scale=scale)
        seconds = time.perf_counter() - started
        sweeps = sum(recording.sweeps for recording in report.recordings)
        size = sum(path.stat().st_size for path in (Path(scratch) / "sim").rglob("*") if path.is_file())
        print(
            f"{preset} (scale {scale:g}): {len(report.recordings)} recordings, {sweeps} sweeps, "
            f"{size / 1e6:.0f} MB in {seconds:.1f} s ({sweeps / seconds:.0f} sweeps/s)"
        )
        print(report.describe())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--full-scale", action="store_true", help="also time uchile-full-scale at --scale")
    parser.add_argument("--scale", type=float, default=0.1)
    args = parser.parse_args()
    for beams, mode in ((32, "1024x10"), (32, "512x10"), (128, "512x10"), (128, "1024x10")):
        sweep_figures(beams, mode, args.repeat)
    preset_figures("uchile-mini", 1.0)
    if args.full_scale:
        preset_figures("uchile-full-scale", args.scale)


if __name__ == "__main__":
    main()
