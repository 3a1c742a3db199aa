"""Parameter grids of the dust filters, ``--param`` parsing, and choosing a grid's best candidate.

LIDROR's grid is the one UCHILE-Dust searched (mu, R_min, phi, N; alpha fixed at 0.006134);
the other methods' grids are ours, around the values their authors suggest
(``docs/evaluate.md``). A parameter given with ``--param`` is pinned: the grid varies only the
others. Candidates come in grid order (each axis ascending, the last axis fastest), and the best
by the chosen score wins, the first of equals; an undefined score loses to any defined one.
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING, Any

from dustdata.evaluate.filters import METHODS, method_params

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from dustdata.evaluate.filters import DustFilter
    from dustdata.evaluate.metrics import Confusion

#: Values each method's grid tries, per parameter; parameters not listed keep their default.
GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "ror": {"radius": (0.05, 0.1, 0.2, 0.5), "n": (2, 3, 5, 8)},
    "sor": {"k": (4, 8, 16), "std_ratio": (0.5, 1.0, 2.0)},
    "dror": {"beta": (1.0, 3.0, 5.0), "r_min": (0.01, 0.04, 0.1), "n": (2, 3, 5)},
    "lior": {"mu": (90.0, 100.0, 110.0), "radius": (0.05, 0.1, 0.2), "n": (2, 3, 5)},
    "lidror": {"mu": (90.0, 100.0, 110.0), "r_min": (0.001, 0.01), "phi": (0.01, 0.05, 0.1), "n": (4, 6, 8)},
    "prelabel": {},
}

#: Scores a grid search may select by.
SELECT_SCORES = ("f1", "accuracy", "iou", "precision", "recall")


def parse_params(method: str, given: Sequence[str]) -> dict[str, Any]:
    """``["mu=90", "n=4"]`` as typed values of ``method``'s parameters.

    Raises:
        ValueError: not ``key=value``, an unknown key, or a value of the wrong type.
    """
    defaults = method_params(METHODS[method])
    values: dict[str, Any] = {}
    for item in given:
        key, equals, text = item.partition("=")
        key = key.strip()
        if not equals:
            raise ValueError(f"{item!r} is not key=value")
        if key not in defaults:
            known = ", ".join(defaults) or "none"
            raise ValueError(f"{method} has no parameter {key!r} (its parameters: {known})")
        kind = type(defaults[key])
        try:
            value = kind(text.strip())
        except ValueError:
            raise ValueError(f"{key}={text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if value < 0:
            raise ValueError(f"{key}={text!r} must not be negative")
        values[key] = value
    return values


def make_filter(method: str, values: Mapping[str, Any]) -> DustFilter:
    """The filter ``method`` with ``values`` over its defaults."""
    return METHODS[method](**values)


def candidates(method: str, pinned: Mapping[str, Any]) -> list[DustFilter]:
    """Every combination of ``method``'s grid, the ``pinned`` parameters held fixed."""
    defaults = method_params(METHODS[method])
    axes = {
        name: (pinned[name],) if name in pinned else GRIDS[method].get(name, (default,))
        for name, default in defaults.items()
    }
    combinations = itertools.product(*axes.values())
    return [
        make_filter(method, {name: type(defaults[name])(value) for name, value in zip(axes, combination, strict=True)})
        for combination in combinations
    ]


def best_index(scores: Sequence[Confusion], select: str) -> int:
    """Index of the candidate whose ``select`` score is highest (the first of equals)."""
    best, best_value = 0, None
    for index, confusion in enumerate(scores):
        value = confusion.scores()[select]
        if value is not None and (best_value is None or value > best_value):
            best, best_value = index, value
    return best
