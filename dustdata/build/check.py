"""``dustdata check``: verify a build folder against what its build recorded, rebuilding nothing.

Every part file, ``frames.parquet`` and ``manifest.json`` is read in full and compared with
the size and SHA-256 recorded when it was written (:mod:`dustdata.build.state`); missing
files, partitions the manifest does not list and foreign files inside a partition are
named too. Then, cheaply (Parquet footers and two columns), the frames and points per
recording in ``frames.parquet`` and the manifest are compared with the part files. Each
problem is one :class:`~dustdata.dataset.integrity.Damage` line naming the file.
"""

from __future__ import annotations

import fcntl
import json
import time
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow.parquet as pq

from dustdata.build import STATE_DIR
from dustdata.build.pipeline import LOCK_FILE
from dustdata.build.state import (
    STORE_FILES,
    STORE_RECORD,
    part_relative,
    read_state,
    read_store_record,
    recorded_files,
    state_path,
)
from dustdata.dataset.integrity import Damage, FileRecord, verify_all
from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.dataset.store import FRAMES_FILE, POINTS_DIR
from dustdata.errors import StoreError

if TYPE_CHECKING:
    from collections.abc import Iterator


@dataclass(frozen=True, slots=True)
class CheckResult:
    """What :func:`check_build` found: every damaged file, and how much it read."""

    out: Path
    damage: tuple[Damage, ...]
    files: int
    size: int
    seconds: float

    @property
    def ok(self) -> bool:
        """True when every file holds what its build wrote."""
        return not self.damage

    def describe(self) -> str:
        """One line per damaged file, then the totals."""
        verdict = "OK" if self.ok else f"{len(self.damage)} problem(s)"
        rate = self.size / self.seconds / 1e6 if self.seconds > 0 else 0.0
        totals = (
            f"{self.out}: {self.files} files, {self.size / 1e6:,.1f} MB verified in {self.seconds:.2f} s "
            f"({rate:,.0f} MB/s): {verdict}"
        )
        return "\n".join([*(damage.describe() for damage in self.damage), totals])


def check_build(out: Path) -> CheckResult:
    """Verify every file of the build folder ``out``.

    Raises:
        StoreError: ``out`` is not a build folder, or a build is writing to it.
    """
    started = time.monotonic()
    out = Path(out)
    if not (out / STATE_DIR).is_dir():
        raise StoreError(f"{out}: not a build folder (no {STATE_DIR}/ of dustdata build)")
    with _shared_lock(out):
        store_files, damage = _store_files(out)
        damage.extend(verify_all(store_files))
        damaged = {item.path for item in damage}
        manifest = None if out / MANIFEST_FILE in damaged else _read_manifest(out)
        names = _recording_names(out, manifest)
        part_files, missing_records = _part_files(out, names)
        damage.extend([*missing_records, *verify_all(part_files)])
        expected = [*store_files, *part_files]
        damage.extend(_foreign(out, names, {path for path, _ in expected}))
        damaged = {item.path for item in damage}
        if out / FRAMES_FILE not in damaged:
            damage.extend(_row_counts(out, names, manifest, damaged))
    size = sum(record.size for path, record in expected if path not in damaged)
    return CheckResult(out, tuple(damage), len(expected), size, time.monotonic() - started)


@contextmanager
def _shared_lock(out: Path) -> Iterator[None]:
    """Hold a shared lock on the build's lock file, so that no build changes files while they are read."""
    path = out / LOCK_FILE
    if not path.is_file():
        yield
        return
    with path.open("rb") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError as error:
            raise StoreError(f"{out}: a build is writing here (lock {path} is held); check when it is done") from error
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _read_manifest(out: Path) -> dict[str, Any] | None:
    try:
        document = json.loads((out / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return document if isinstance(document, dict) else None


def _recording_names(out: Path, manifest: dict[str, Any] | None) -> list[str]:
    """The recordings of the build: the (intact) manifest's, else those with a state."""
    if manifest is not None:
        with suppress(KeyError, TypeError):
            return sorted(str(entry["name"]) for entry in manifest["recordings"])
    return sorted(path.stem for path in (out / STATE_DIR).glob("*.json") if path.name != STORE_RECORD)


def _store_files(out: Path) -> tuple[list[tuple[Path, FileRecord]], list[Damage]]:
    """``frames.parquet`` and ``manifest.json`` with their records, or the damage of a missing record."""
    store = read_store_record(out)
    if store is None:
        damage = [Damage(out / STATE_DIR / STORE_RECORD, "missing or unreadable")]
        return [], damage + [Damage(out / name, "missing") for name in STORE_FILES if not (out / name).is_file()]
    return [(out / name, record) for name, record in sorted(store.items())], []


def _part_files(out: Path, names: list[str]) -> tuple[list[tuple[Path, FileRecord]], list[Damage]]:
    """Every recording's part files with their records, and the damage of missing records."""
    expected: list[tuple[Path, FileRecord]] = []
    damage: list[Damage] = []
    for name in names:
        state = read_state(out, name)
        files = None if state is None else recorded_files(state)
        if files is None:
            problem = "missing or unreadable" if state is None else "records no checksums (an older dustdata wrote it)"
            damage.append(Damage(state_path(out, name), problem))
            part = out / part_relative(name)
            if not part.is_file():
                damage.append(Damage(part, "missing"))
            continue
        expected.extend((out / relative, record) for relative, record in sorted(files.items()))
    return expected, damage


def _foreign(out: Path, names: list[str], expected: set[Path]) -> list[Damage]:
    """Partitions the manifest does not list and files in a partition that no build wrote."""
    damage: list[Damage] = []
    known = set(names)
    points = out / POINTS_DIR
    for partition in sorted(points.glob("recording=*")) if points.is_dir() else []:
        if partition.name.removeprefix("recording=") not in known:
            damage.append(Damage(partition, f"a partition {MANIFEST_FILE} does not list"))
            continue
        damage.extend(
            Damage(path, "not written by dustdata build", "readers of points/ include it: move it")
            for path in sorted(partition.iterdir())
            if path not in expected and not path.name.startswith((".", "_"))
        )
    return damage


def _row_counts(out: Path, names: list[str], manifest: dict[str, Any] | None, damaged: set[Path]) -> list[Damage]:
    """Frames and points per recording in frames.parquet and the manifest against the part files' footers."""
    frames_path = out / FRAMES_FILE
    try:
        table = pq.read_table(frames_path, columns=["recording", "n_points"])
    except (OSError, ValueError) as error:  # pyarrow raises ArrowInvalid (a ValueError) for a broken file
        return [Damage(frames_path, f"unreadable ({error})")]
    grouped = table.group_by("recording").aggregate([("n_points", "sum"), ("n_points", "count")]).to_pylist()
    in_frames = {row["recording"]: (row["n_points_count"], row["n_points_sum"]) for row in grouped}
    listed: dict[str, tuple[Any, Any]] = {}
    if manifest is not None:
        listed = {entry["name"]: (entry.get("frames"), entry.get("points")) for entry in manifest.get("recordings", [])}
    damage = [
        Damage(frames_path, f"holds frames of recording {name!r}, which the manifest does not list")
        for name in sorted(set(in_frames) - set(names))
    ]
    for name in names:
        part = out / part_relative(name)
        if part in damaged or not part.is_file():
            continue
        rows = pq.ParquetFile(part).metadata.num_rows
        frames, points = in_frames.get(name, (0, 0))
        if points != rows:
            problem = f"recording {name!r}: {points} points in {frames} frames, its part file holds {rows}"
            damage.append(Damage(frames_path, problem))
        listed_frames, listed_points = listed.get(name, (frames, rows))
        if listed_points != rows:
            problem = f"recording {name!r}: lists {listed_points} points, its part file holds {rows}"
            damage.append(Damage(out / MANIFEST_FILE, problem))
        if listed_frames != frames:
            problem = f"recording {name!r}: lists {listed_frames} frames, {FRAMES_FILE} holds {frames}"
            damage.append(Damage(out / MANIFEST_FILE, problem))
    return damage
