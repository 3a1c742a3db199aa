"""S3DIS text writing next to ``numpy.savetxt`` on the same points.

1. A build: the simulator's ``uchile-mini`` preset (``dustdata simulate --scale``)
   built into a temporary folder, or an existing build (``--build``).
2. ``write_s3dis`` end to end (read the store frame by frame, format, write every room
   and class file, meta files), best and median of ``--repeat`` runs after one warm-up.
3. The same export with ``numpy.savetxt`` formatting the lines (``%.3f %.3f %.3f %d %d
   %d``, the same bytes but for "-0.000") and everything else unchanged: the same frames
   read the same way, the same files written.
4. Formatting alone, in memory: ``xyz_gray_lines`` and ``numpy.savetxt`` into a buffer.

Prints points per second for each and the ratio (the target is at least 5x), and the
peak resident memory (frame-by-frame streaming keeps it near one frame's worth).
Asserts nothing.

Usage: .venv/bin/python benchmarks/exports_text.py [--scale 0.1] [--repeat 3] [--build BUILD]
"""

from __future__ import annotations

import argparse
import io
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dustdata.dataset.store import iter_frames
from dustdata.views.build_input import open_build
from dustdata.views.s3dis import CLASS_NAMES, DECIMALS, MIN_CLASS_POINTS, intensity_scale, write_s3dis
from dustdata.views.text import xyz_gray_lines

if TYPE_CHECKING:
    from collections.abc import Callable

SAVETXT_FORMAT = "%.3f %.3f %.3f %d %d %d"


def prepare(scale: float, tmp: Path) -> Path:
    """Simulate uchile-mini at ``scale`` and build it; return the build."""
    sim, out = tmp / "sim", tmp / "build"
    started = time.perf_counter()
    for argv in (
        ["simulate", str(sim), "--scale", str(scale)],
        ["build", str(sim / "dataset.toml"), "--out", str(out)],
    ):
        subprocess.run([sys.executable, "-m", "dustdata", *argv], check=True, capture_output=True)
    print(f"simulated and built uchile-mini --scale {scale} in {time.perf_counter() - started:.1f} s")
    return out


def savetxt_lines(x: np.ndarray, y: np.ndarray, z: np.ndarray, gray: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.savetxt(buffer, np.column_stack([x, y, z, gray, gray, gray]), fmt=SAVETXT_FORMAT)
    return buffer.getvalue()


def savetxt_export(build: Path, out: Path) -> int:
    """The S3DIS rooms written with savetxt formatting, otherwise as ``write_s3dis`` does; return points."""
    written = 0
    with open_build(build) as built:
        scale = intensity_scale(built)
        for area, subset in enumerate(built.subsets, start=1):
            for recording in (r for r in built.recordings if r.subset == subset):
                for frame in iter_frames(built.path, recording.name):
                    points, label = frame.points, frame.points["label"]
                    gray = scale.gray(points["intensity"])
                    texts = {}
                    for value, name in CLASS_NAMES.items():
                        chosen = np.flatnonzero(label == value)
                        if len(chosen) >= MIN_CLASS_POINTS:
                            xyz = [points[axis][chosen].astype(np.float64) for axis in "xyz"]
                            texts[name] = savetxt_lines(*xyz, gray[chosen])
                            written += len(chosen)
                    if texts:
                        room_name = f"{recording.name}_{frame.frame:05d}"
                        room = out / f"Area_{area}" / room_name
                        (room / "Annotations").mkdir(parents=True)
                        for name, text in texts.items():
                            (room / "Annotations" / f"{name}_1.txt").write_bytes(text)
                        (room / f"{room_name}.txt").write_bytes(b"".join(texts.values()))
    return written


def timed(run: Callable[[], object]) -> float:
    started = time.perf_counter()
    run()
    return time.perf_counter() - started


def end_to_end(build: Path, tmp: Path, repeat: int) -> None:
    """write_s3dis and the savetxt export, run in turns (a load spike hits both alike); best and median."""
    ours_out, theirs_out = tmp / "s3dis", tmp / "s3dis-savetxt"
    summary = write_s3dis(build, ours_out)  # warm-up: compiles or loads the kernel, fills the page cache

    def run_savetxt() -> None:
        shutil.rmtree(theirs_out, ignore_errors=True)
        theirs_out.mkdir()
        savetxt_export(build, theirs_out)

    ours, theirs = [], []
    for _ in range(repeat):
        ours.append(timed(lambda: write_s3dis(build, ours_out)))
        theirs.append(timed(run_savetxt))
    points = summary.points
    for name, times in (("write_s3dis", ours), ("same export, savetxt", theirs)):
        print(
            f"{name + ':':23} {points / min(times) / 1e6:6.2f} M points/s (best of {repeat}; median "
            f"{points / statistics.median(times) / 1e6:.2f}), {min(times):.2f} s for {points:,} points"
        )
    median = statistics.median(theirs) / statistics.median(ours)
    print(f"ratio end to end:       {min(theirs) / min(ours):6.1f}x best, {median:.1f}x median (target >= 5x)")
    size = sum(path.stat().st_size for path in ours_out.rglob("*.txt"))
    print(f"text written:           {size / 1e6:,.1f} MB ({size / points:.1f} bytes a point, room and class files)")


def formatting_only(build: Path, repeat: int) -> None:
    """Format one large frame's points both ways, in memory."""
    with open_build(build) as built:
        scale = intensity_scale(built)
        largest = max(built.recordings, key=lambda recording: int(recording.n_points.max(initial=0)))
        frame = max(iter_frames(built.path, largest.name), key=lambda item: item.n_points)
    x, y, z = (frame.points[axis] for axis in "xyz")
    gray = scale.gray(frame.points["intensity"])
    wide = [values.astype(np.float64) for values in (x, y, z)]
    ours, theirs = [], []
    for _ in range(repeat):
        ours.append(timed(lambda: xyz_gray_lines(x, y, z, gray, DECIMALS)))
        theirs.append(timed(lambda: savetxt_lines(*wide, gray)))
    count = frame.n_points
    print(f"formatting alone ({count:,} points of one frame, in memory):")
    print(f"  xyz_gray_lines:       {count / min(ours) / 1e6:6.2f} M points/s")
    print(f"  numpy.savetxt:        {count / min(theirs) / 1e6:6.2f} M points/s")
    print(f"  ratio:                {min(theirs) / min(ours):6.1f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=0.1, help="share of each uchile-mini recording to simulate")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs of each variant")
    parser.add_argument("--build", type=Path, help="an existing build (default: simulate and build one)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="dustdata-exports-text-") as name:
        tmp = Path(name)
        build = args.build or prepare(args.scale, tmp)
        end_to_end(build, tmp, args.repeat)
        formatting_only(build, args.repeat)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory:   {peak:,.0f} MB")


if __name__ == "__main__":
    main()
