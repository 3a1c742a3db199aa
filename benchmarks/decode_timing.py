"""CPU of decoding a config's static PCAP recordings, warm and in-process, against another checkout: run as a script.

Reads every PCAP of CONFIG's recordings (and of their references) with this
checkout's dustdata and, with ``--against CHECKOUT``, with that checkout's,
loaded under another name in the same process (its modules' ``dustdata``
imports rewritten), the two alternating repeat by repeat so that both meet the
same load. Per checkout and repeat, in thread CPU: the record walk alone
(every record of the captures found, window by window, from arrays in
memory), reading the lidar packets (record walk, headers, fragments joined,
packets selected: ``lidar_runs``) and the whole decode into Frames (that,
sweeps assembled, points decoded, each frame hashed); then, without hashing,
the decode again and what the build does next with each frame, split in two:
the echo merge and distance filter with the config's ``[defaults]``
(``steps.echoes.echo_mask``, ``steps.distance.filter_distance``).
Prints the best and median of ``--repeats`` and a SHA-256 of every frame's
point columns, decoded and kept: equal digests, the same points. Warm (one untimed pass first)
and without the build around it; the whole command's figures are
``build.py``'s and ``ingest.py``'s.

Usage: python benchmarks/decode_timing.py CONFIG [--repeats N] [--against CHECKOUT]
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.machinery
import importlib.util
import re
import statistics
import sys
import time
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence
    from types import ModuleType

#: The name another checkout's package is loaded under.
AGAINST = "against_dustdata"


class _RenamedLoader(importlib.machinery.SourceFileLoader):
    """Loads a module of another checkout with its ``dustdata`` imports pointing at :data:`AGAINST`.

    Compiled from the source every time: the checkout's cached bytecode
    imports ``dustdata``, and the renamed code is never cached beside it.
    """

    def get_code(self, fullname: str) -> Any:
        """The module's code, its imports of ``dustdata`` renamed."""
        del fullname
        source = Path(self.path).read_text(encoding="utf-8")
        source = re.sub(r"\b(from|import) dustdata\b", rf"\1 {AGAINST}", source)
        return compile(source, self.path, "exec", dont_inherit=True)


class _AgainstFinder:
    """Finds ``against_dustdata.*`` in another checkout's ``dustdata`` folder."""

    def __init__(self, checkout: Path) -> None:
        self.root = checkout / "dustdata"

    def find_spec(self, name: str, path: object = None, target: object = None) -> importlib.machinery.ModuleSpec | None:
        """The spec of one of the other checkout's modules, else None."""
        del path, target
        if name != AGAINST and not name.startswith(AGAINST + "."):
            return None
        parts = name.split(".")[1:]
        folder = self.root.joinpath(*parts)
        if (folder / "__init__.py").is_file():
            file = folder / "__init__.py"
            return importlib.util.spec_from_file_location(
                name, file, loader=_RenamedLoader(name, str(file)), submodule_search_locations=[str(folder)]
            )
        file = folder.with_suffix(".py")
        if file.is_file():
            return importlib.util.spec_from_file_location(name, file, loader=_RenamedLoader(name, str(file)))
        return None


def captures(config: Path) -> list[tuple[Path, Path]]:
    """Every PCAP (and its metadata) a config's recordings and references read, each once."""
    document = tomllib.loads(config.read_text(encoding="utf-8"))
    found: dict[Path, Path] = {}
    for recording in document.get("recordings", []):
        for entry in (recording, recording.get("reference") or {}):
            path, meta = entry.get("path"), entry.get("meta")
            if isinstance(path, str) and path.endswith(".pcap"):
                capture = config.parent / path
                found[capture] = config.parent / meta if meta else capture.with_suffix(".json")
    return list(found.items())


def walk(package: ModuleType, captures: Sequence[Any]) -> tuple[float, int]:
    """Thread CPU of finding every record of the captures (given as arrays), window by window; how many."""
    walk_type = package.formats.pcap.walk.RecordWalk
    records = 0
    started = time.thread_time()
    for data in captures:
        record_walk = walk_type(data, little_endian=True, limit=1 << 18, head_bytes=64)
        position = 24
        while position + 16 <= len(data):
            offsets, position = record_walk.window(position, 4 << 20, 2048)
            records += len(offsets)
    return time.thread_time() - started, records


def decode(package: ModuleType, files: Sequence[tuple[Path, Path]]) -> tuple[float, float, str]:
    """Thread CPU of reading the lidar packets, then of decoding into Frames; a digest of the points."""
    source_type = package.sources.ouster_pcap.PcapSource
    digest = hashlib.sha256()
    started = time.thread_time()
    for capture, meta in files:
        for _ in source_type(capture, meta=meta).lidar_runs():
            pass
    reading = time.thread_time() - started
    started = time.thread_time()
    for capture, meta in files:
        for frame in source_type(capture, meta=meta).frames(capture.stem):
            for name in sorted(frame.points):
                digest.update(frame.points[name].tobytes())
    return reading, time.thread_time() - started, digest.hexdigest()[:16]


def merged_and_filtered(
    package: ModuleType, files: Sequence[tuple[Path, Path]], defaults: dict[str, Any]
) -> tuple[float, float, str]:
    """Thread CPU of decoding (no hashing), then of merging echoes and filtering; a digest of the kept points."""
    source_type = package.sources.ouster_pcap.PcapSource
    echo_mask, filter_distance = package.steps.echoes.echo_mask, package.steps.distance.filter_distance
    mode, tolerance = defaults.get("echoes", "merge"), float(defaults.get("echo_tolerance_mm", 50.0))
    low, high = float(defaults.get("min_range_m", 0.3)), float(defaults.get("max_range_m", 120.0))
    kept = []
    steps = 0.0
    started = time.thread_time()
    for capture, meta in files:
        for frame in source_type(capture, meta=meta).frames(capture.stem):
            step_started = time.thread_time()
            kept.append(filter_distance(frame, low, high, None, echo_mask(frame, mode, tolerance)))
            steps += time.thread_time() - step_started
    total = time.thread_time() - started
    digest = hashlib.sha256()
    for frame in kept:
        for name in sorted(frame.points):
            digest.update(frame.points[name].tobytes())
    return total - steps, steps, digest.hexdigest()[:16]


def main() -> None:
    """Time the checkouts alternately and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--against", type=Path, help="another checkout, alternated with this one")
    args = parser.parse_args()
    if not args.config.is_file():
        parser.error(f"{args.config}: no such config")
    if args.against is not None and not (args.against / "dustdata" / "sources" / "ouster_pcap.py").is_file():
        parser.error(f"{args.against}: not a dustdata checkout (no dustdata/sources/ouster_pcap.py)")
    files = captures(args.config.resolve())
    if not files:
        raise SystemExit(f"{args.config}: no PCAP recordings")
    defaults = tomllib.loads(args.config.read_text(encoding="utf-8")).get("defaults", {})
    packages = {"this": importlib.import_module("dustdata")}
    modules = ("sources.ouster_pcap", "steps.echoes", "steps.distance")
    for module in modules:
        importlib.import_module(f"dustdata.{module}")
    if args.against is not None:
        sys.meta_path.insert(0, _AgainstFinder(args.against.resolve()))
        for module in modules:
            importlib.import_module(f"{AGAINST}.{module}")
        packages["against"] = sys.modules[AGAINST]
    importlib.import_module("dustdata.formats.pcap.walk")
    arrays = [np.fromfile(capture, dtype=np.uint8) for capture, _ in files]
    little_endian = all(data[:4].tobytes() in (b"\xd4\xc3\xb2\xa1", b"\x4d\x3c\xb2\xa1") for data in arrays)
    for package in packages.values():
        decode(package, files)  # warm: first-use costs left out
        merged_and_filtered(package, files, defaults)
    timings: dict[str, list[tuple[float, ...]]] = {name: [] for name in packages}
    digests: dict[str, set[str]] = {name: set() for name in packages}
    for repeat in range(args.repeats):
        names = list(packages) if repeat % 2 == 0 else list(reversed(packages))
        for name in names:
            walked, records = walk(packages[name], arrays) if little_endian else (0.0, 0)
            reading, frames, digest = decode(packages[name], files)
            decoded, steps, kept_digest = merged_and_filtered(packages[name], files, defaults)
            timings[name].append((walked, reading, frames, decoded, steps, decoded + steps))
            digests[name].add(f"{digest}, kept {kept_digest}, {records} records")
    print(f"{len(files)} captures of {args.config}; thread CPU s, best / median of {args.repeats}, warm")
    print(f"{'':28s}" + "".join(f" {name + ' best':>13s} {'median':>7s}" for name in packages))
    labels = (
        "record walk alone",
        "reading lidar packets",
        "decoding into Frames (all)",
        "decoding, not hashed",
        "echo merge, distance filter",
        "decode, merge, filter",
    )
    for column, label in enumerate(labels):
        cells = "".join(
            f" {min(t[column] for t in timings[n]):13.3f} {statistics.median(t[column] for t in timings[n]):7.3f}"
            for n in packages
        )
        print(f"{label:28s}{cells}")
    for name, found in digests.items():
        differs = " (differs between repeats!)" if len(found) > 1 else ""
        print(f"{name}: points sha256 {' / '.join(sorted(found))}{differs}")


if __name__ == "__main__":
    main()
