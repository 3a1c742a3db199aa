"""What ``moving_cues.py`` and ``static_cues.py`` share: another checkout's modules, timers, the table.

Both replay a build's recorded pre-label inputs in-process with this checkout's
modules and, loaded under other names, another checkout's; each timed
function's thread CPU is summed per run, and the runs alternate repeat by
repeat so that both meet the same load.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

Kept = TypeVar("Kept")

#: A timed function: (module, attribute path or paths separated by "|", the first found timed; label).
Timed = tuple[str, str, str]


def arguments(description: str, needed: str, *, cues_off: bool = False) -> argparse.Namespace:
    """CONFIG, ``--repeats``, ``--against`` (a checkout with ``dustdata/steps/prelabel/<needed>``), ``--cues-off``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("config", type=Path)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--against", type=Path, help="another checkout, alternated with this one")
    if cues_off:
        parser.add_argument("--cues-off", action="store_true", help="also each checkout with every cue off")
    args = parser.parse_args()
    if args.against is not None and not (args.against / "dustdata" / "steps" / "prelabel" / needed).is_file():
        parser.error(f"{args.against}: not a dustdata checkout (no dustdata/steps/prelabel/{needed})")
    return args


def recorded(record: Callable[[Path], list[Kept]], config: Path, none: str) -> list[Kept]:
    """``record(config)``, exiting with a one-line message on a bad config or when it records ``none``."""
    from dustdata.errors import DustdataError  # noqa: PLC0415

    try:
        recordings = record(config)
    except DustdataError as error:
        raise SystemExit(str(error)) from None
    if not recordings:
        raise SystemExit(f"{config}: {none}")
    return recordings


def foreign(checkout: Path, names: Sequence[str], package: str = "dustdata.steps.prelabel") -> dict[str, ModuleType]:
    """``checkout``'s modules ``names`` of ``package`` (in import order), loaded as ``against_<name>``.

    Their imports of each other go to these copies; everything else is this checkout's.
    """
    modules: dict[str, ModuleType] = {}
    for name in names:
        path = checkout.joinpath(*package.split("."), f"{name}.py")
        if not path.is_file():
            continue
        source = path.read_text(encoding="utf-8")
        for other in names:
            source = source.replace(f"from {package}.{other} import", f"from against_{other} import")
        module = ModuleType(f"against_{name}")
        sys.modules[module.__name__] = module  # dataclasses look their module up
        exec(compile(source, str(path), "exec"), module.__dict__)
        modules[name] = module
    return modules


def install(modules: dict[str, ModuleType], seconds: dict[str, float], timed_functions: Sequence[Timed]) -> None:
    """Wrap the timed functions of ``modules`` where their callers look them up."""
    for module_name, paths, label in timed_functions:
        path = next((path for path in paths.split("|") if _has(modules, path)), paths.split("|")[-1])
        *owner_path, name = path.split(".")
        owner: Any = next(  # the module that defines it, else (an older checkout) any module that has it
            (module for module in modules.values() if _defines(module, owner_path[0] if owner_path else name)),
            modules.get(module_name),
        )
        if owner is None:
            continue
        for part in owner_path:
            owner = getattr(owner, part)
        held = owner.__dict__.get(name)
        if held is None:  # a function the other checkout does not have: printed as 0
            continue
        original = held.__func__ if isinstance(held, classmethod) else held
        wrapped = functools.wraps(original)(_timer(original, label, seconds))
        setattr(owner, name, classmethod(wrapped) if isinstance(held, classmethod) else wrapped)
        for other in modules.values():  # a module function the other module imported under its name
            if not owner_path and getattr(other, name, None) is original:
                setattr(other, name, wrapped)


def _timer(original: Callable[..., Any], label: str, seconds: dict[str, float]) -> Callable[..., Any]:
    """``original``, adding its thread CPU to ``seconds[label]``."""

    def timed(*args: Any, **kwargs: Any) -> Any:
        started = time.thread_time()
        try:
            return original(*args, **kwargs)
        finally:
            seconds[label] = seconds.get(label, 0.0) + time.thread_time() - started

    return timed


def _has(modules: dict[str, ModuleType], path: str) -> bool:
    """Whether one of ``modules`` defines the first part of ``path``."""
    return any(_defines(module, path.split(".", maxsplit=1)[0]) for module in modules.values())


def _defines(module: ModuleType, name: str) -> bool:
    """Whether ``module`` defines ``name`` (not merely imports it)."""
    return getattr(getattr(module, name, None), "__module__", None) == module.__name__


def alternate(
    runs: Sequence[str],
    replay: Callable[[str], str],
    seconds: dict[str, dict[str, float]],
    timed_functions: Sequence[Timed],
    repeats: int,
) -> tuple[dict[str, dict[str, list[float]]], dict[str, set[str]]]:
    """Per run, each label's seconds of every repeat and the digests ``replay(run)`` gave."""
    timings = {name: {label: list[float]() for _, _, label in timed_functions} for name in runs}
    digests = {name: set[str]() for name in runs}
    for repeat in range(repeats):
        for name in runs if repeat % 2 == 0 else list(reversed(runs)):
            seconds[name].clear()
            digests[name].add(replay(name))
            for label, values in timings[name].items():
                values.append(seconds[name].get(label, 0.0))
    return timings, digests


def print_table(
    heading: str,
    timings: dict[str, dict[str, list[float]]],
    digests: dict[str, set[str]],
    timed_functions: Sequence[Timed],
    repeats: int,
) -> None:
    """Per function each run's best and median, then each run's digests."""
    print(f"{heading}; thread CPU s, best / median of {repeats}")
    print(f"{'function':36s}" + "".join(f" {name + ' best':>13s} {'median':>7s}" for name in timings))
    for _, _, label in timed_functions:
        cells = "".join(f" {min(timings[n][label]):13.3f} {statistics.median(timings[n][label]):7.3f}" for n in timings)
        print(f"{label:36s}{cells}")
    for name, found in digests.items():
        print(f"{name}: sha256 {' / '.join(sorted(found))}{' (differs between repeats!)' if len(found) > 1 else ''}")
