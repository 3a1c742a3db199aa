"""What dustdata writes, and how: atomic files, output folders it owns, names safe as paths.

Every output goes to a temporary sibling and is renamed when complete, so a reader never
sees half a file and an interrupted write can simply be repeated. Every command that writes
a folder goes through one policy (:func:`claim_folder`, :func:`replace_folder`): a folder is
created, or it is ours (a ``.dustdata`` marker naming the command that made it) and may be
updated, or it is refused with one line. Nothing outside what a command wrote is deleted.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from contextlib import contextmanager, suppress
from typing import TYPE_CHECKING

from dustdata.errors import InvalidNameError, OutputError

if TYPE_CHECKING:
    from collections.abc import Callable, Collection, Iterator
    from pathlib import Path

#: The file that marks a folder as a dustdata output, and of which command.
MARKER = ".dustdata"
#: Names that become path components: a letter or digit first, then letters, digits, ``.``, ``_``, ``-``.
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
NAME_MAX_LENGTH = 128
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.(?P<role>tmp|old)-[0-9a-f]{8}$")


def check_name(name: str, what: str) -> str:
    """Return ``name`` if it is safe as one path component, else raise naming ``what`` it is."""
    if not re.fullmatch(NAME_PATTERN, name) or len(name) > NAME_MAX_LENGTH:
        msg = (
            f"{what} {name!r} is not a safe name: use letters, digits, '.', '_' and '-' "
            f"(a letter or digit first, at most {NAME_MAX_LENGTH} characters)"
        )
        raise InvalidNameError(msg)
    return name


def temporary_sibling(path: Path, role: str = "tmp") -> Path:
    """A hidden, unique name beside ``path`` to write to before renaming."""
    return path.with_name(f".{path.name}.{role}-{uuid.uuid4().hex[:8]}")


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling of ``path``; rename it onto ``path`` on success."""
    tmp = temporary_sibling(path)
    try:
        yield tmp
        if path.is_dir() and tmp.is_dir():
            shutil.rmtree(path)
        tmp.replace(path)
    except BaseException:
        _remove(tmp)
        raise


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with suppress(FileNotFoundError):
            path.unlink()


def _os_error(path: Path, doing: str, error: OSError) -> OutputError:
    return OutputError(f"{path}: cannot {doing}: {error.strerror or error}")


def marker_kind(folder: Path) -> str | None:
    """The command that made ``folder`` (from its marker), or None when it has no readable marker."""
    try:
        document = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    kind = document.get("made_by") if isinstance(document, dict) else None
    return kind if isinstance(kind, str) else None


def _write_marker(folder: Path, kind: str) -> None:
    text = json.dumps({"made_by": kind, "tool": "dustdata"}, sort_keys=True) + "\n"
    marker = folder / MARKER
    if marker.is_file() and marker.read_text(encoding="utf-8") == text:
        return
    try:
        with atomic_path(marker) as tmp:
            tmp.write_text(text, encoding="utf-8")
    except OSError as error:
        raise _os_error(folder, "write to the folder", error) from error


def _check_target(path: Path) -> None:
    """Refuse what can never be an output folder: a link, a file, a parent that is not a folder."""
    if path.is_symlink():
        raise OutputError(f"{path}: is a symbolic link; give the folder it points to, or a new folder")
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: is a file, not a folder; give a new or empty folder")
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{parent}: is a file, not a folder")


def _check_writable(path: Path) -> None:
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: is not writable (read-only folder or filesystem)")


def claim_folder(path: Path, kind: str, *, adopt: Callable[[Path], bool] | None = None) -> Path:
    """Make ``path`` an output folder of ``kind`` that may be updated in place, or refuse it.

    A missing or empty folder is created and marked. A folder marked by another command, or
    holding files no dustdata command made, is refused. ``adopt`` recognises folders of
    ``kind`` made before markers existed; they are marked and used.

    Raises:
        OutputError: the folder is not ours, not a folder, or not writable.
    """
    _check_target(path)
    if not path.exists():
        try:
            path.mkdir(parents=True)
        except OSError as error:
            raise _os_error(path, "create the folder", error) from error
    found = marker_kind(path)
    if found is None and _holds_more_than_temporaries(path) and not (adopt is not None and adopt(path)):
        raise OutputError(
            f"{path}: is not empty and was not made by dustdata {kind}; give a new or empty folder "
            "(nothing in it was changed)"
        )
    if found is not None and found != kind:
        raise OutputError(f"{path}: holds the output of dustdata {found}, not of {kind}; give another folder")
    _check_writable(path)
    _write_marker(path, kind)
    return path


def _holds_more_than_temporaries(folder: Path) -> bool:
    """True when ``folder`` holds anything but our own half-written files (a kill before its marker)."""
    return any(_TEMPORARY.match(entry.name) is None for entry in folder.iterdir())


def clean_stale_siblings(path: Path) -> None:
    """Finish or undo what an interrupted :func:`replace_folder` left beside ``path``.

    A killed swap leaves ``.<name>.old-<id>`` (the previous output, moved aside) and
    ``.<name>.tmp-<id>`` (the new one, maybe incomplete). If ``path`` is missing, the
    previous output is moved back; then every leftover of ours is removed.
    """
    if not path.parent.is_dir():
        return
    leftovers: dict[str, list[Path]] = {"tmp": [], "old": []}
    for entry in sorted(path.parent.iterdir()):
        match = _TEMPORARY.match(entry.name)
        if match is not None and match["name"] == path.name:
            leftovers[match["role"]].append(entry)
    if not path.exists() and leftovers["old"]:
        leftovers["old"].pop(0).rename(path)
    for entry in [*leftovers["tmp"], *leftovers["old"]]:
        _remove(entry)


@contextmanager
def replace_folder(path: Path, kind: str, owned: Collection[str] | Callable[[str], bool]) -> Iterator[Path]:
    """Yield a new folder beside ``path``; swap it in by rename when the block succeeds.

    ``path`` must be missing, empty, or an output of ``kind`` holding nothing but the
    entries ``owned`` names (a collection of names, or a test of a name for outputs whose
    entries vary, e.g. one folder per area) and the marker: a user's file inside is never
    deleted. The old output is removed only after the new one is in place.

    Raises:
        OutputError: ``path`` is not ours to replace, or cannot be written.
    """
    _check_target(path)
    clean_stale_siblings(path)
    if path.exists():
        _check_replaceable(path, kind, owned)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temporary_sibling(path)
        tmp.mkdir()
    except OSError as error:
        raise _os_error(path.parent, "create a folder in it", error) from error
    try:
        yield tmp
        _write_marker(tmp, kind)
        _swap(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def _check_replaceable(path: Path, kind: str, owned: Collection[str] | Callable[[str], bool]) -> None:
    entries = sorted(entry.name for entry in path.iterdir())
    if not entries:
        return
    found = marker_kind(path)
    if found != kind:
        made = f"holds the output of dustdata {found}" if found else f"was not made by dustdata {kind}"
        raise OutputError(f"{path}: is not empty and {made}; give a new or empty folder (nothing was changed)")
    ours = owned if callable(owned) else set(owned).__contains__
    foreign = [name for name in entries if name != MARKER and not ours(name)]
    if foreign:
        raise OutputError(
            f"{path}: holds {foreign[0]!r}, which dustdata {kind} did not write; move it out or give another "
            "folder (nothing was changed)"
        )
    _check_writable(path)


def _swap(new: Path, path: Path) -> None:
    """Put ``new`` at ``path``: the old folder moved aside first, removed once ``new`` is in place."""
    if not path.exists():
        new.rename(path)
        return
    old = temporary_sibling(path, "old")
    path.rename(old)
    new.rename(path)
    shutil.rmtree(old, ignore_errors=True)
