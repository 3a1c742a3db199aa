"""``dustdata verify``: check a release wherever it was downloaded, trusting nothing in it.

Checks, each problem one line: every digest of ``SHA256SUMS`` (paths in it relative, no
``..``), no listed file missing and no file unlisted, no symbolic link or special file
(none is followed), every data file's schema, the split lists disjoint and equal to what
each split's data files hold, the card's contents table equal to the data, and the
sha256 of each file ``croissant.json`` names equal to ``SHA256SUMS``. Parquet is
read with pyarrow only; nothing is unpickled or executed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.dataset.integrity import file_sha256
from dustdata.dataset.splits import SPLITS_FILE
from dustdata.views.parquet import CARRIED_PREFIX, HF_SPLITS, ROW_SCHEMA, row_schema
from dustdata.views.release.checksums import UNLISTED, parse_sums, walk
from dustdata.views.release.contents import SHARD_NAME, count_data, parse_contents
from dustdata.views.release.layout import (
    CARD_FILE,
    CROISSANT_FILE,
    DATA_DIR,
    SPLITS_DIR,
    SUMS_FILE,
    ReleaseError,
    check_relative,
)


@dataclass(frozen=True, slots=True)
class VerifyResult:
    """What :func:`verify_release` found: files checked and every problem."""

    root: Path
    checked: int
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """True when nothing is wrong."""
        return not self.problems

    def describe(self) -> str:
        """One line, then one line per problem."""
        if self.ok:
            return f"{self.root}: release verified: {self.checked} files, checksums, schemas, splits and card agree"
        return "\n".join([f"{self.root}: {len(self.problems)} problem(s)", *(f"  {line}" for line in self.problems)])


def _check_files(root: Path) -> tuple[int, list[str], bool]:
    """Digests, missing, unlisted, links; and whether the tree is safe to read further."""
    problems: list[str] = []
    try:
        digests, problems = parse_sums((root / SUMS_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as error:
        return 0, [f"{SUMS_FILE}: cannot read ({error})"], False
    entries = {entry.path: entry.kind for entry in walk(root)}
    safe = True
    for path, kind in entries.items():
        if kind == "link":
            problems.append(f"{path}: is a symbolic link (a release holds none; not followed)")
            safe = False
        elif kind != "file":
            problems.append(f"{path}: is not a regular file")
            safe = False
        elif path not in digests and path not in UNLISTED:
            problems.append(f"{path}: is not listed in {SUMS_FILE}")
    checked = 0
    for path, digest in sorted(digests.items()):
        found = entries.get(path)
        if found is None:
            problems.append(f"{path}: listed in {SUMS_FILE} but missing")
        elif found == "file":
            checked += 1
            if file_sha256(root / path) != digest:
                problems.append(f"{path}: sha256 differs from {SUMS_FILE} (damaged or changed)")
    return checked, problems, safe


def _type_name(kind: pa.DataType) -> str:
    """A type as Parquet keeps it without a stored Arrow schema: fixed-size lists read back as lists."""
    if pa.types.is_list(kind) or pa.types.is_fixed_size_list(kind) or pa.types.is_large_list(kind):
        return f"list<{_type_name(kind.value_type)}>"
    return str(kind)


def _shape(schema: pa.Schema) -> list[tuple[str, str]]:
    return [(field.name, _type_name(field.type)) for field in schema]


def _check_schemas(root: Path) -> list[str]:
    problems = []
    shapes: set[tuple[tuple[str, str], ...]] = set()
    names = [path.name for path in sorted((root / DATA_DIR).iterdir())] if (root / DATA_DIR).is_dir() else []
    if not names:
        problems.append(f"{DATA_DIR}/: holds no data files")
    for name in names:
        if not SHARD_NAME.match(name):
            problems.append(f"{DATA_DIR}/{name}: not a data file name (<split>-NNNNN-of-MMMMM.parquet)")
            continue
        try:
            schema = pq.read_schema(root / DATA_DIR / name)
        except (OSError, ValueError) as error:
            problems.append(f"{DATA_DIR}/{name}: not readable Parquet ({error})")
            continue
        carried = [field.name for field in schema][len(ROW_SCHEMA) :]
        carried = [name for name in carried if name.startswith(CARRIED_PREFIX)]
        found, expected = _shape(schema), _shape(row_schema(carried))
        shapes.add(tuple(found))
        if found != expected:
            wrong = next((a for a, b in zip([*found, ("", "")], [*expected, ("", "")], strict=False) if a != b), None)
            problems.append(f"{DATA_DIR}/{name}: schema differs from the release's row schema (at {wrong})")
    if len(shapes) > 1:
        problems.append(f"{DATA_DIR}/: the data files do not share one schema ({len(shapes)} different)")
    return problems


def _listed(root: Path) -> tuple[dict[str, set[tuple[str, int]]], list[str]]:
    """Each split's frames as the lists name them, and a problem per frame in two splits."""
    listed: dict[str, set[tuple[str, int]]] = {split: set() for split in HF_SPLITS.values()}
    problems = []
    owner: dict[tuple[str, int], str] = {}
    for ours, split in HF_SPLITS.items():
        for path in sorted((root / SPLITS_DIR).glob(f"*/{ours}.txt")):
            try:
                lines = path.read_text(encoding="utf-8").splitlines()
            except (OSError, UnicodeDecodeError) as error:
                problems.append(f"{path.relative_to(root).as_posix()}: cannot read ({error})")
                continue
            for line in lines:
                recording, _, frame = line.rpartition("/")
                if not recording or not frame.isdigit():
                    problems.append(f"{path.relative_to(root).as_posix()}: bad line {line!r}")
                    continue
                key = (recording, int(frame))
                if key in owner and owner[key] != split:
                    problems.append(f"{SPLITS_DIR}/: {line} is in both {owner[key]} and {split}")
                owner[key] = split
                listed[split].add(key)
    return listed, problems


def _check_splits_and_card(root: Path) -> list[str]:
    if not (root / SPLITS_DIR / SPLITS_FILE).is_file():
        return [f"{SPLITS_DIR}/{SPLITS_FILE}: missing"]
    listed, problems = _listed(root)
    try:
        contents = count_data(root / DATA_DIR)
    except (OSError, ValueError, KeyError) as error:
        return [*problems, f"{DATA_DIR}/: cannot be counted ({error})"]
    for split, frames in contents.frames.items():
        if frames != listed[split]:
            extra, missing = len(frames - listed[split]), len(listed[split] - frames)
            problems.append(
                f"{DATA_DIR}/{split}-*: {extra} frame(s) not in the split lists, {missing} listed but absent"
            )
    try:
        stated = parse_contents((root / CARD_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as error:
        return [*problems, f"{CARD_FILE}: cannot read ({error})"]
    if stated is None:
        problems.append(f"{CARD_FILE}: has no contents table")
    else:
        for key in sorted(set(stated) | set(contents.counts)):
            if stated.get(key) != contents.counts.get(key):
                problems.append(
                    f"{CARD_FILE}: {key[0]} {key[1]}: states {stated.get(key)} (point clouds, points, dust), "
                    f"the data holds {contents.counts.get(key)}"
                )
    return problems


def _check_croissant(root: Path, digests: dict[str, str]) -> list[str]:
    """Every FileObject of croissant.json names a listed file by a plain relative path, with its digest."""
    try:
        document = json.loads((root / CROISSANT_FILE).read_text(encoding="utf-8"))
        objects = [entry for entry in document["distribution"] if entry.get("@type") == "cr:FileObject"]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        return [f"{CROISSANT_FILE}: not readable Croissant metadata ({error})"]
    problems = []
    for entry in objects:
        url = str(entry.get("contentUrl", ""))
        why = check_relative(url)
        if why is not None:
            problems.append(f"{CROISSANT_FILE}: contentUrl {url!r} {why}; refused")
        elif entry.get("sha256") != digests.get(url):
            problems.append(f"{CROISSANT_FILE}: {url}: its sha256 differs from {SUMS_FILE}")
    return problems


def verify_release(root: Path) -> VerifyResult:
    """Check the release at ``root``; every problem found is in the result.

    Raises:
        ReleaseError: ``root`` is not a folder (a link to one is refused too).
    """
    root = Path(root)
    if root.is_symlink() or not root.is_dir():
        raise ReleaseError(f"{root}: is not a release folder")
    checked, problems, safe = _check_files(root)
    try:
        digests, _ = parse_sums((root / SUMS_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):
        digests = {}
    if safe:
        problems += _check_croissant(root, digests)
        problems += _check_schemas(root)
        if not any(problem.startswith(f"{DATA_DIR}/") for problem in problems):
            problems += _check_splits_and_card(root)
    return VerifyResult(root, checked, tuple(problems))
