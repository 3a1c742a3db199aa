"""What store verification costs: a no-op ``dustdata build`` and ``dustdata check``.

1. A dataset: the simulator's ``uchile-mini`` preset (``dustdata simulate --scale``) built
   into a temporary folder, or an existing config and build (``--config``, ``--out``).
2. A no-op ``dustdata build`` (fresh process, whole command, median of ``--repeat`` runs)
   three ways: as shipped (size plus "unchanged since the state was written", one
   ``stat`` per part file), the size-only check it replaces, and a full SHA-256 of every
   part file on every build (what trusting nothing would cost).
3. ``dustdata check`` (fresh process): warm (files in the page cache) and cold (the
   store's pages dropped with ``posix_fadvise``), with its verify rate in MB/s.
4. In-memory hash rates (SHA-256, BLAKE2b, xxHash's XXH3 when installed) and what the
   figures mean for a 500 M point store.

Prints figures; asserts nothing.

Usage: .venv/bin/python benchmarks/check.py [--scale 0.25] [--repeat 5] [--config CONFIG --out BUILD]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable

ROOT = Path(__file__).resolve().parents[1]
POINTS_500M = 500_000_000

#: Runs the CLI with ``partition_intact`` replaced by the variant named first, in a fresh interpreter.
CLI_SCRIPT = """
import sys
sys.path.insert(0, {here!r})
import check as bench
import dustdata.build.state as state
state.partition_intact = bench.variants()[sys.argv[1]]
from dustdata.cli import main
main(sys.argv[2:])
"""


def size_only(out: Path, name: str, recorded: dict[str, Any]) -> bool:
    """The check the shipped one replaces: the part file has the recorded size."""
    from dustdata.build.state import recorded_files  # noqa: PLC0415

    del name
    files = recorded_files(recorded)
    return files is not None and all(
        (out / relative).is_file() and (out / relative).stat().st_size == record.size
        for relative, record in files.items()
    )


def never_intact(out: Path, name: str, recorded: dict[str, Any]) -> bool:
    """No cheap trust: every part file is hashed on every build."""
    del out, name, recorded
    return False


def variants() -> dict[str, Callable[[Path, str, dict[str, Any]], bool]]:
    """The cheap partition checks compared, by name."""
    from dustdata.build.state import partition_intact  # noqa: PLC0415

    return {"shipped": partition_intact, "size-only": size_only, "full-hash": never_intact}


def command(variant: str, *argv: str) -> list[str]:
    return [sys.executable, "-c", CLI_SCRIPT.format(here=str(Path(__file__).parent)), variant, *argv]


def timed(argv: list[str]) -> tuple[float, str]:
    """Wall time of one fresh process and its stdout; fails loudly."""
    started = time.perf_counter()
    completed = subprocess.run(argv, capture_output=True, text=True, check=False, cwd=ROOT)
    wall = time.perf_counter() - started
    if completed.returncode != 0:
        raise SystemExit(f"{' '.join(argv[3:])} failed ({completed.returncode}):\n{completed.stdout}{completed.stderr}")
    return wall, completed.stdout


def prepare(args: argparse.Namespace, tmp: Path) -> tuple[Path, Path]:
    if args.config is not None:
        config = args.config
    else:
        started = time.perf_counter()
        sim = tmp / "sim"
        timed(command("shipped", "simulate", str(sim), "--preset", "uchile-mini", "--scale", str(args.scale)))
        config = sim / "dataset.toml"
        print(f"simulated uchile-mini --scale {args.scale} in {time.perf_counter() - started:.1f} s")
    out = args.out if args.out is not None else tmp / "built"
    wall, _ = timed(command("shipped", "build", str(config), "--out", str(out)))
    print(f"built (or brought up to date) {out} in {wall:.1f} s")
    return config, out


def store_files(out: Path) -> list[Path]:
    return [*sorted(path for path in out.rglob("*.parquet") if "labels" not in path.parts), out / "manifest.json"]


def drop_cache(files: list[Path]) -> None:
    """Drop the pages of these files from the page cache (clean pages only; nothing else is touched)."""
    for path in files:
        descriptor = os.open(path, os.O_RDONLY)
        try:
            os.fsync(descriptor)
            os.posix_fadvise(descriptor, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(descriptor)


def no_op_builds(config: Path, out: Path, repeat: int) -> dict[str, float]:
    """Whole-command times, the variants taking turns in rotating order (after a warm-up run), as load varies."""
    names = list(variants())
    walls: dict[str, list[float]] = {name: [] for name in names}
    timed(command("shipped", "build", str(config), "--out", str(out)))
    for turn in range(repeat):
        for variant in names[turn % len(names) :] + names[: turn % len(names)]:
            wall, stdout = timed(command(variant, "build", str(config), "--out", str(out)))
            if " 0 recordings built" not in stdout:
                raise SystemExit(f"not a no-op build ({variant}):\n{stdout}")
            walls[variant].append(wall)
    medians = {variant: statistics.median(times) for variant, times in walls.items()}
    for variant, times in walls.items():
        print(f"no-op dustdata build, {variant:9}: median {medians[variant]:.2f} s, best {min(times):.2f} s")
    return medians


def planning_checks(config: Path, out: Path, repeat: int) -> dict[str, float]:
    """The up-to-date check of every recording alone (in this process, warm), per variant."""
    import dustdata.build.state as state  # noqa: PLC0415
    from dustdata.dataset.config import load_config  # noqa: PLC0415

    recordings = load_config(config).recordings
    shipped = state.partition_intact
    medians = {}
    try:
        for variant, check in variants().items():
            state.partition_intact = check
            walls = []
            for _ in range(repeat):
                started = time.perf_counter()
                if not all(
                    state.unchanged(recording, out, state.read_state(out, recording.name) or {})
                    for recording in recordings
                ):
                    raise SystemExit(f"{out} is not up to date")
                walls.append(time.perf_counter() - started)
            medians[variant] = statistics.median(walls)
    finally:
        state.partition_intact = shipped
    print(
        f"up-to-date check of {len(recordings)} recordings (states read, inputs and part files checked): "
        + ", ".join(f"{variant} {seconds * 1e3:,.1f} ms" for variant, seconds in medians.items())
    )
    return medians


def checks(out: Path, files: list[Path], repeat: int) -> dict[str, float]:
    rates = {}
    for label in ("warm", "cold"):
        walls, verify_rates = [], []
        for _ in range(repeat):
            if label == "cold":
                drop_cache(files)
            wall, stdout = timed(command("shipped", "check", str(out)))
            match = re.search(r"verified in ([0-9.]+) s \(([0-9,]+) MB/s\): OK", stdout)
            if match is None:
                raise SystemExit(f"unexpected check output:\n{stdout}")
            walls.append(wall)
            verify_rates.append(float(match.group(2).replace(",", "")))
        rates[label] = statistics.median(verify_rates)
        print(
            f"dustdata check, {label}: whole command median {statistics.median(walls):.2f} s, "
            f"verify {rates[label]:,.0f} MB/s (median)"
        )
    return rates


def hash_rates() -> dict[str, float]:
    data = os.urandom(256 << 20)
    makers = {"sha256": hashlib.sha256, "blake2b": hashlib.blake2b}
    try:
        import xxhash  # noqa: PLC0415 - optional, never a dependency

        makers["xxh3_128"] = xxhash.xxh3_128
    except ImportError:
        print("xxhash not installed: XXH3 not measured")
    rates = {}
    for name, make in makers.items():
        best = 0.0
        for _ in range(3):
            digest = make()
            started = time.perf_counter()
            digest.update(data)
            best = max(best, len(data) / (time.perf_counter() - started) / 1e6)
        rates[name] = best
    print("in-memory hash, one core: " + ", ".join(f"{name} {rate:,.0f} MB/s" for name, rate in rates.items()))
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=0.25, help="share of each uchile-mini recording to simulate")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--config", type=Path, help="an existing dataset.toml (default: simulate one)")
    parser.add_argument("--out", type=Path, help="an existing build of --config to reuse (default: build one)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="dustdata-bench-check-") as tmp_text:
        config, out = prepare(args, Path(tmp_text))
        files = store_files(out)
        size = sum(path.stat().st_size for path in files)
        parts = [path for path in files if path.name.startswith("part-")]
        points = sum(int(_rows(path)) for path in parts)
        print(f"store: {len(parts)} part files, {size / 1e6:,.1f} MB, {points:,} points ({size / points:.1f} B/point)")
        no_op_builds(config, out, args.repeat)
        plan = planning_checks(config, out, args.repeat)
        rates = checks(out, files, args.repeat)
        hash_rates()
        big = POINTS_500M * size / points
        scale = POINTS_500M / points
        print(
            f"500 M points ~ {big / 1e9:.1f} GB: dustdata check ~ {big / 1e6 / rates['warm']:,.0f} s warm, "
            f"~ {big / 1e6 / rates['cold']:,.0f} s cold; hashing every part file on every no-op build would add "
            f"~ {plan['full-hash'] * scale:,.0f} s, the shipped check ~ {plan['shipped'] * 1e3:,.0f} ms "
            "(one stat per part file, as many files as recordings)"
        )


def _rows(path: Path) -> int:
    import pyarrow.parquet as pq  # noqa: PLC0415

    return int(pq.ParquetFile(path).metadata.num_rows)


if __name__ == "__main__":
    main()
