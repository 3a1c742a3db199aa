"""End-to-end ``dustdata build`` figures: real-time factor, points/s, peak RSS.

1. The simulator's ``uchile-mini`` preset (``dustdata simulate OUT --preset
   uchile-mini``) when the command is available, else a synthetic stand-in
   (tests/build_scene.py: a box room with a dust blob, OS0-32 x 512 sized,
   static and moving recordings). Prints recording seconds per wall second,
   points/s and the build's peak RSS, for ``--jobs`` 1 and the default.
2. Peak RSS of building a 10 s and a 60 s synthetic recording (static and
   moving, 20 reference frames): memory must not grow with the recording's
   length (target: 60 s <= 1.2 x 10 s).

Each build runs in its own process; peak RSS is that of the largest process
(the build or one worker) and of all of them together (sampled every 20 ms). Prints figures; asserts nothing.

Usage: .venv/bin/python benchmarks/build.py [--skip-simulator] [--jobs N]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
#: Synthetic robot speed; the box room is 20 m long, so 60 s stays inside it.
SPEED_M_S = 0.2

SYNTHETIC_CONFIG = """
[dataset]
name = "synthetic-benchmark"
version = "0.0.0"

[[subsets]]
name = "interior"
kind = "static"

[[subsets]]
name = "caren"
kind = "moving"

[[recordings]]
subset = "interior"
name = "static"
path = "raw/static.scene"
reference = {{ frames = "0:20" }}
frames = "20:"
truth = "truth.parquet"

[[recordings]]
subset = "caren"
name = "moving"
path = "raw/moving.scene"
reference = {{ path = "raw/moving_clean.scene", frames = "{moving_reference}" }}
truth = "truth.parquet"
"""

BUILD_SCRIPT = """
import json, resource, sys, threading, time
import psutil
sys.path.insert(0, {tests!r})
peak = {{"largest": 0, "total": 0}}
def watch():
    me = psutil.Process()
    while True:
        sizes = []
        for process in [me, *me.children(recursive=True)]:
            try:
                sizes.append(process.memory_info().rss)
            except psutil.Error:
                pass
        peak["largest"] = max(peak["largest"], max(sizes))
        peak["total"] = max(peak["total"], sum(sizes))
        time.sleep(0.02)
threading.Thread(target=watch, daemon=True).start()
import build_scene
from dustdata.build.pipeline import build_dataset
opener = build_scene.open_scene if {synthetic!r} else None
kwargs = {{"opener": opener}} if opener else {{}}
started = time.monotonic()
result = build_dataset({config!r}, {out!r}, jobs={jobs!r}, force=True, **kwargs)
wall = time.monotonic() - started
summaries = result.summaries
print(json.dumps({{
    "wall_s": wall,
    "frames": sum(s.frames for s in summaries),
    "points": sum(s.points for s in summaries),
    "failed": [o.name for o in result.failed],
    "table": result.describe(),
    "peak_rss_kib": max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, peak["largest"] // 1024),
    "peak_total_rss_kib": peak["total"] // 1024,
}}))
"""


def run_build(config: Path, out: Path, *, jobs: int | None, synthetic: bool) -> dict[str, object]:
    """Build in a child process; return its report plus the child's peak RSS."""
    script = BUILD_SCRIPT.format(tests=str(TESTS), synthetic=synthetic, config=str(config), out=str(out), jobs=jobs)
    completed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        raise SystemExit(f"build failed:\n{completed.stderr}")
    report: dict[str, object] = json.loads(completed.stdout.strip().splitlines()[-1])
    report["peak_rss_mib"] = int(report["peak_rss_kib"]) / 1024.0  # type: ignore[call-overload]
    report["peak_total_rss_mib"] = int(report["peak_total_rss_kib"]) / 1024.0  # type: ignore[call-overload]
    return report


def recording_seconds(out: Path) -> float:
    """Sum over recordings of the time their built frames span (10 Hz sweeps)."""
    import pyarrow.parquet as pq  # noqa: PLC0415

    frames = pq.read_table(out / "frames.parquet", columns=["recording", "t_start_ns", "t_end_ns"]).to_pylist()
    spans: dict[str, list[int]] = {}
    for row in frames:
        span = spans.setdefault(row["recording"], [row["t_start_ns"], row["t_end_ns"]])
        span[0] = min(span[0], row["t_start_ns"])
        span[1] = max(span[1], row["t_end_ns"])
    # a sweep lasts 0.1 s: count the last one fully
    return sum((end - start) / 1e9 + 0.1 for start, end in spans.values())


def write_synthetic(root: Path, seconds: float, *, full_reference: bool) -> Path:
    """Static recording (20 dust-free lead-in frames) and a moving one with a clean drive as reference.

    ``full_reference``: the clean drive covers the whole path (what a real
    moving reference is); otherwise only its first 20 frames are used, so the
    reference is the same size for every recording length.
    """
    sys.path.insert(0, str(TESTS))
    import build_scene  # noqa: PLC0415

    raw = root / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    frames = round(seconds * 10) + 20
    sizes = {"rings": 32, "columns": 512}
    build_scene.write_scene(raw / "static.scene", frames=frames, dust_from=20, seed=1, **sizes)
    moving = frames - 20
    build_scene.write_scene(raw / "moving.scene", frames=moving, seed=2, speed_m_s=SPEED_M_S, **sizes)
    build_scene.write_scene(
        raw / "moving_clean.scene", frames=moving, seed=3, speed_m_s=SPEED_M_S, dust_probability=0.0, **sizes
    )
    build_scene.write_truth(root / "truth.parquet", {"static": raw / "static.scene", "moving": raw / "moving.scene"})
    config = root / "dataset.toml"
    config.write_text(SYNTHETIC_CONFIG.format(moving_reference=":" if full_reference else "0:20"), encoding="utf-8")
    return config


def write_synthetic_elsewhere(root: Path, seconds: float, *, full_reference: bool) -> Path:
    """:func:`write_synthetic` in a child process, so this process stays small.

    (A child forked from a large parent starts with the parent's peak RSS.)
    """
    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import build; from pathlib import Path; "
        f"build.write_synthetic(Path({str(root)!r}), {seconds!r}, full_reference={full_reference!r})"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    return root / "dataset.toml"


def simulate_mini(root: Path) -> Path | None:
    """Run the simulator's uchile-mini preset; ``None`` when the command is not available."""
    out = root / "sim"
    command = [sys.executable, "-m", "dustdata", "simulate", str(out), "--preset", "uchile-mini"]
    started = time.monotonic()
    completed = subprocess.run(command, capture_output=True, text=True, check=False, cwd=ROOT)
    if completed.returncode != 0 or not (out / "dataset.toml").is_file():
        reason = completed.stderr.strip().splitlines()[-1:] or ["no output"]
        print(f"simulator not available ({reason[0]}); using synthetic data")
        return None
    print(f"simulated uchile-mini in {time.monotonic() - started:.1f} s")
    return out / "dataset.toml"


def report(name: str, result: dict[str, object], seconds: float) -> None:
    wall = float(result["wall_s"])  # type: ignore[arg-type]
    points = int(result["points"])  # type: ignore[call-overload]
    print(
        f"{name}: {result['frames']} point clouds, {points:,} points, {seconds:.1f} recording s in {wall:.2f} wall s "
        f"= {seconds / wall:.1f}x real time, {points / wall / 1e6:.2f} M points/s, "
        f"peak RSS {result['peak_rss_mib']:.0f} MiB (largest process), "
        f"{result['peak_total_rss_mib']:.0f} MiB (all processes)"
    )
    if result["failed"]:
        print(f"  failed: {result['failed']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-simulator", action="store_true", help="use the synthetic stand-in only")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="dustdata-bench-") as tmp_text:
        tmp = Path(tmp_text)
        config = None if args.skip_simulator else simulate_mini(tmp)
        synthetic = config is None
        if config is None:
            config = write_synthetic_elsewhere(tmp / "end-to-end", seconds=30.0, full_reference=True)
        for jobs in sorted({1, args.jobs}):
            out = tmp / f"built-{jobs}"
            result = run_build(config, out, jobs=jobs, synthetic=synthetic)
            report(f"{'synthetic' if synthetic else 'uchile-mini'} --jobs {jobs}", result, recording_seconds(out))
        print(result["table"])

        peaks = {}
        for seconds in (10.0, 60.0):
            root = tmp / f"length-{seconds:.0f}"
            length_config = write_synthetic_elsewhere(root, seconds, full_reference=False)
            result = run_build(length_config, root / "out", jobs=1, synthetic=True)
            peaks[seconds] = float(result["peak_rss_mib"])  # type: ignore[arg-type]
            report(f"{seconds:.0f} s synthetic recording", result, recording_seconds(root / "out"))
        print(f"peak RSS 60 s / 10 s = {peaks[60.0] / peaks[10.0]:.2f} (target <= 1.2)")


if __name__ == "__main__":
    main()
