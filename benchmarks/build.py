"""End-to-end ``dustdata build`` figures: real-time factor, points/s, store size, peak RSS, per-step profile.

Headline: the whole ``dustdata build`` command (a fresh process: imports,
input hashing, decoding, pre-labeling, writing, splits) of the simulator's
``uchile-mini``, best and median of --runs alternated runs per --jobs value,
as recording seconds of the kept frames (0.1 s a sweep) per wall second.
Beside it, labeled warm, ``build_dataset()`` timed after its imports, and a
per-step profile of a ``--jobs 1`` build (benchmarks/step_profile.py).

1. The simulator's ``uchile-mini`` preset (``dustdata simulate OUT --preset
   uchile-mini``) when the command is available, else a synthetic stand-in
   (tests/build_scene.py: a box room with a dust blob, OS0-32 x 512 sized,
   static and moving recordings). Prints recording seconds per wall second,
   points/s and the build's peak RSS, for ``--jobs`` 1 and the default.
2. Peak RSS of building a 10 s and a 60 s synthetic recording (static and
   moving, 20 reference frames): memory must not grow with the recording's
   length (target: 60 s <= 1.1 x 10 s).

``--against DIR`` (another commit's work tree, e.g. ``git worktree add``) runs
every measurement with that checkout too: its whole commands alternate with
this one's, the step profiles and peak RSS are printed side by side, and the
change of the real-time factor (best whole command) against it is printed. CPU
time (user + system) counts every process of a build, the fork server's
workers included (this process adopts them as a sub-reaper).

``--against-set key=value`` (repeatable) alternates this checkout's build with
this checkout's build of the same data with those ``[defaults] prelabel``
settings (TOML values) changed, e.g. every cue off (``coherence=false``,
``reflectivity=false``, ``persistence=false``, ``second_return=false``,
``surface_model=false``, ``map_second_return=false``, ``map_solid=false``,
``map_coherence=false``; docs/prelabel.md): what the cues cost in real-time
factor, printed as the change of the best whole command. ``--against-cues-off``
is every on/off setting of the pre-labeler false at once: the build a free
labeler could at best approach (the range test against the reference remains). The changed config is
written into a temporary folder beside links to the config's own folder's
entries (its recordings stay where they are). With ``--config`` only.

Each build runs in its own process; peak RSS is that of the largest process
(the build or one worker) and of all of them together (sampled every 20 ms). Prints figures; asserts nothing.

Usage: .venv/bin/python benchmarks/build.py [--skip-simulator] [--jobs N] [--runs 3] [--config TOML] [--against DIR]
       [--against-set key=value ... | --against-cues-off]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import fields
from pathlib import Path
from statistics import median

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
sys.path.insert(0, str(ROOT / "benchmarks"))

from processes import (  # noqa: E402
    adopt_orphans,
    alternate,
    best,
    compile_bytecode,
    least_cpu,
    middle,
    run_process,
    run_tree,
)

#: Seconds of recording per sweep (the simulated sensors run at 10 Hz).
SWEEP_S = 0.1
#: ``-P``: dustdata from ``PYTHONPATH`` (the checkout being timed), never from the working
#: directory, which ``-m`` and ``-c`` otherwise put first on ``sys.path``.
BUILD_COMMAND = (sys.executable, "-P", "-m", "dustdata", "build")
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


def run_build(
    config: Path, out: Path, *, jobs: int | None, synthetic: bool, env: dict[str, str] | None = None
) -> dict[str, object]:
    """Build in a child process (``env``: another checkout's); return its report plus the child's peak RSS."""
    script = BUILD_SCRIPT.format(tests=str(TESTS), synthetic=synthetic, config=str(config), out=str(out), jobs=jobs)
    command = [sys.executable, "-P", "-c", script]  # -P: see BUILD_COMMAND
    completed = subprocess.run(command, capture_output=True, text=True, check=False, env=env or checkout_env(ROOT))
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


def kept_frames(out: Path) -> tuple[int, int, int]:
    """(frames, points, bytes of points/) of a build."""
    import pyarrow.parquet as pq  # noqa: PLC0415

    frames = pq.read_table(out / "frames.parquet", columns=["n_points"])
    size = sum(path.stat().st_size for path in (out / "points").rglob("*.parquet"))
    return frames.num_rows, int(sum(frames.column("n_points").to_pylist())), size


def fresh(out: Path) -> Path:
    """``out``, emptied: a first build, which hashes every input (a rebuild reuses the last hashes)."""
    shutil.rmtree(out, ignore_errors=True)
    return out


def checkout_env(checkout: Path) -> dict[str, str]:
    """The environment that runs ``dustdata`` from ``checkout`` (another commit's work tree)."""
    return {**os.environ, "PYTHONPATH": str(checkout)}


def cues_off() -> list[str]:
    """``name=false`` for every on/off setting of this checkout's pre-labeler (``PrelabelParams``' bool fields)."""
    from dustdata.steps.prelabel.params import PrelabelParams  # noqa: PLC0415 - this checkout's

    return [f"{field.name}=false" for field in fields(PrelabelParams) if field.type in ("bool", bool)]


def with_prelabel_settings(config: Path, settings: list[str], folder: Path) -> Path:
    """``config`` with ``settings`` (``key=value``, TOML values) in its ``[defaults] prelabel`` table, in ``folder``.

    ``folder`` gets links to every other entry of the config's folder, so that the
    config's relative paths (recordings, truth) still resolve.
    """
    text = config.read_text(encoding="utf-8")
    if "prelabel" in tomllib.loads(text).get("defaults", {}):
        raise SystemExit(f"{config}: [defaults] already has a prelabel table; --against-set adds one")
    table = "prelabel = { " + ", ".join(settings) + " }"
    lines = text.splitlines(keepends=True)
    if "[defaults]\n" in lines:
        at = lines.index("[defaults]\n") + 1
        lines[at:at] = [table + "\n"]
    else:
        lines = ["[defaults]\n", table + "\n", "\n", *lines]
    changed = "".join(lines)
    try:
        parsed = tomllib.loads(changed)["defaults"]["prelabel"]
    except tomllib.TOMLDecodeError as error:
        raise SystemExit(f"--against-set {settings}: not TOML key=value pairs ({error})") from error
    folder.mkdir(parents=True, exist_ok=True)
    for entry in sorted(config.parent.resolve().iterdir()):
        if entry.name != config.name:
            (folder / entry.name).symlink_to(entry)
    (folder / config.name).write_text(changed, encoding="utf-8")
    from dustdata.dataset.config import load_config  # noqa: PLC0415 - this checkout's, as the build runs it
    from dustdata.errors import ConfigError  # noqa: PLC0415

    try:
        load_config(folder / config.name)  # an unknown key or a bad value fails here, before any build
    except ConfigError as error:
        raise SystemExit(f"--against-set {' '.join(settings)}: {error}") from error
    print(f"against-set: prelabel = {parsed}")
    return folder / config.name


def cold_headline(
    configs: dict[str, Path], tmp: Path, jobs_values: list[int], runs: int, checkouts: dict[str, Path]
) -> None:
    """Whole ``dustdata build`` commands, alternated between the --jobs values and the variants.

    A variant (``checkouts`` and ``configs`` share its name) is a checkout building a config.
    """
    commands = {
        (name, jobs): (
            lambda jobs=jobs, name=name, checkout=checkout: run_tree(
                [
                    *BUILD_COMMAND,
                    str(configs[name]),
                    "--out",
                    str(fresh(tmp / f"cold-{name}-{jobs}")),
                    "--jobs",
                    str(jobs),
                ],
                env=checkout_env(checkout),
            )
        )
        for jobs in jobs_values
        for name, checkout in checkouts.items()
    }
    results = alternate(commands, runs)  # type: ignore[arg-type]
    stores: dict[str, tuple[int, int]] = {}
    for (name, jobs), runs_of in results.items():
        frames, points, size = kept_frames(tmp / f"cold-{name}-{jobs}")
        stores[name] = points, size
        seconds = frames * SWEEP_S
        print(
            f"HEADLINE {name}: dustdata build --jobs {jobs}, whole command: best {best(runs_of):.2f} s "
            f"(median {middle(runs_of):.2f} s of {runs}) = {seconds / best(runs_of):.1f}x real time "
            f"({frames} kept frames = {seconds:.0f} s), {points / best(runs_of) / 1e6:.2f} M points/s, "
            f"CPU best {least_cpu(runs_of):.1f} s (median {median(run.cpu_s for run in runs_of):.1f} s, "
            "all processes), "
            f"peak RSS {max(run.peak_rss_mib for run in runs_of):.0f} MiB (build process)"
        )
    for name, (points, size) in stores.items():  # each checkout's own store (their encodings may differ)
        per_point = size / points
        print(f"  store points/ ({name}): {size / 1e6:.1f} MB, {points / 1e6:.2f} M points = {per_point:.2f} B/point")
    for other, what in (("against", "the --against checkout's build"), ("set", "the --against-set build")):
        if "this" not in checkouts or other not in checkouts:
            continue
        for jobs in jobs_values:
            ours, theirs = best(results[("this", jobs)]), best(results[(other, jobs)])
            print(
                f"  --jobs {jobs}: real-time factor of this against {what}: "
                f"{theirs / ours - 1:+.1%} (best {ours:.2f} s against {theirs:.2f} s)"
            )


def step_profile(configs: dict[str, Path], out: Path, checkouts: dict[str, Path]) -> None:
    """Print where a ``--jobs 1`` build spends its CPU time, step by step, for each variant side by side."""
    script = Path(__file__).with_name("step_profile.py")
    reports = {}
    for name, checkout in checkouts.items():
        run = run_process(
            [sys.executable, str(script), str(configs[name]), str(out / name)], env=checkout_env(checkout)
        )
        reports[name] = (run, json.loads(run.stdout.strip().splitlines()[-1]))
    names = list(reports)
    print("per-step profile, --jobs 1, one process, CPU s (exclusive per step):")
    print(f"  {'step':18s} " + " ".join(f"{name:>16s}" for name in names))
    first = reports[names[0]][1]["steps"]
    for step in sorted(first, key=lambda key: -first[key]):
        cells = []
        for name in names:
            steps, total = reports[name][1]["steps"], reports[name][1]["cpu_s"]
            seconds = float(steps.get(step, 0.0))
            cells.append(f"{seconds:6.2f} s {seconds / total:6.1%}")
        print(f"  {step:18s} " + " ".join(f"{cell:>16s}" for cell in cells))
    totals = [f"{reports[name][1]['cpu_s']:6.2f} s {'':7s}" for name in names]
    print(f"  {'whole process':18s} " + " ".join(f"{cell:>16s}" for cell in totals))
    walls = [f"{reports[name][0].wall_s:6.2f} s wall" for name in names]
    print(f"  {'':18s} " + " ".join(f"{cell:>16s}" for cell in walls))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-simulator", action="store_true", help="use the synthetic stand-in only")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--runs", type=int, default=3, help="alternated whole-command runs per --jobs value")
    parser.add_argument("--config", type=Path, help="an uchile-mini dataset.toml already simulated (default: simulate)")
    parser.add_argument(
        "--against", type=Path, help="another commit's work tree: its whole commands alternate with this one's"
    )
    parser.add_argument(
        "--against-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="[defaults] prelabel setting (TOML value) of a build of this checkout to alternate with; repeatable",
    )
    parser.add_argument(
        "--against-cues-off", action="store_true", help="--against-set with every on/off pre-label setting false"
    )
    args = parser.parse_args()
    if args.against_cues_off:
        args.against_set = [*args.against_set, *cues_off()]
    if args.against_set and args.config is None:
        parser.error("--against-set needs --config (the settings are added to that config)")
    adopt_orphans()
    checkouts = {"this": ROOT} | ({"against": args.against.resolve()} if args.against else {})
    for checkout in checkouts.values():
        compile_bytecode(checkout)
    with tempfile.TemporaryDirectory(prefix="dustdata-bench-") as tmp_text:
        tmp = Path(tmp_text)
        config = None if args.skip_simulator else (args.config or simulate_mini(tmp))
        synthetic = config is None
        if config is None:
            config = write_synthetic_elsewhere(tmp / "end-to-end", seconds=30.0, full_reference=True)
        else:
            variants = dict(checkouts) | ({"set": ROOT} if args.against_set else {})
            configs = dict.fromkeys(checkouts, config)
            if args.against_set:
                configs["set"] = with_prelabel_settings(config, args.against_set, tmp / "against-set")
            cold_headline(configs, tmp, sorted({1, args.jobs}), args.runs, variants)
            step_profile(configs, tmp / "profiled", variants)
        for jobs in sorted({1, args.jobs}):
            out = tmp / f"built-{jobs}"
            result = run_build(config, out, jobs=jobs, synthetic=synthetic)
            name = "synthetic" if synthetic else "uchile-mini"
            report(f"warm (build_dataset() after imports) {name} --jobs {jobs}", result, recording_seconds(out))
        print(result["table"])

        memory_by_length(tmp, checkouts)


def memory_by_length(tmp: Path, checkouts: dict[str, Path]) -> None:
    """Peak RSS of building a 10 s and a 60 s synthetic recording, for each checkout."""
    configs = {
        seconds: write_synthetic_elsewhere(tmp / f"length-{seconds:.0f}", seconds, full_reference=False)
        for seconds in (10.0, 60.0)
    }
    for name, checkout in checkouts.items():
        peaks = {}
        for seconds, length_config in configs.items():
            out = length_config.parent / f"out-{name}"
            result = run_build(length_config, out, jobs=1, synthetic=True, env=checkout_env(checkout))
            peaks[seconds] = float(result["peak_rss_mib"])  # type: ignore[arg-type]
            report(f"{name}: {seconds:.0f} s synthetic recording", result, recording_seconds(out))
        print(f"{name}: peak RSS 60 s / 10 s = {peaks[60.0] / peaks[10.0]:.2f} (target <= 1.1)")


if __name__ == "__main__":
    main()
