"""What ``dustdata evaluate`` found, and its three forms: a terminal table, markdown, JSON.

The markdown table has the shape of UCHILE-Dust's result tables (its Table 4 for LIDROR): one row
per subset with the parameters chosen for it, then accuracy (class-balanced average), precision,
recall and F1 of dust, two decimals; we add dust IoU and an overall row (all subsets' points
pooled). JSON carries the counts behind every score, for machines.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import reduce
from typing import TYPE_CHECKING, Any

from dustdata.evaluate.grid import GRIDS
from dustdata.evaluate.metrics import SCORE_NAMES, Confusion

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

#: How the markdown and table headers name the scores.
SCORE_TITLES = {"accuracy": "Accuracy (avg)", "precision": "Precision", "recall": "Recall", "f1": "F1", "iou": "IoU"}
#: How the markdown header names parameters where the paper has a symbol.
PARAM_TITLES = {"r_min": "R_min", "n": "N"}


@dataclass(frozen=True, slots=True)
class Against:
    """What the filters were scored against, and how many scored points each label source gave."""

    kind: str  # "labels", "manual labels" (the prelabel method) or "truth"
    manual: int = 0
    prelabel: int = 0
    simulation: int = 0
    left_out: int = 0  # unlabeled points (labels) or points not labeled by hand (prelabel method)
    config: str | None = None
    without_truth: tuple[str, ...] = ()

    def describe(self) -> str:
        """One line saying what the scores were computed against."""
        if self.kind == "truth":
            missing = f"; left out, no truth: {', '.join(self.without_truth)}" if self.without_truth else ""
            return f"scored against the ground truth the config {self.config} names{missing}"
        if self.kind == "manual labels":
            return (
                f"scored against the manual labels: {self.manual:,} points "
                f"({self.left_out:,} points without a manual label left out)"
            )
        total = self.manual + self.prelabel + self.simulation
        if self.manual == 0 and self.simulation == 0:
            head = f"scored against the pre-labels (the build has no manual labels): {total:,} points"
        else:
            shares = [
                f"{count:,} {name} ({100 * count / total:.1f} %)"
                for name, count in (
                    ("manual", self.manual),
                    ("pre-label", self.prelabel),
                    ("simulation", self.simulation),
                )
                if count or name != "simulation"
            ]
            head = "scored against the labels: " + ", ".join(shares)
        return head + (f"; {self.left_out:,} unlabeled points left out" if self.left_out else "")

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "kind": self.kind,
            "manual": self.manual,
            "prelabel": self.prelabel,
            "simulation": self.simulation,
            "left_out": self.left_out,
            "config": self.config,
            "without_truth": list(self.without_truth),
            "description": self.describe(),
        }


@dataclass(frozen=True, slots=True)
class SubsetResult:
    """One subset's row: the parameters used, the frames scored, and the counts."""

    name: str
    params: Mapping[str, Any]
    frames: int
    confusion: Confusion
    search: Confusion | None = None  # grid: the chosen candidate's counts on the validation split
    search_frames: int = 0


@dataclass(frozen=True, slots=True)
class Report:
    """The result of one ``dustdata evaluate``."""

    build: str
    method: str
    frames: str  # "all frames" or "<split> split"
    against: Against
    subsets: Sequence[SubsetResult]
    grid: Mapping[str, Any] | None = None  # {"search": "val", "select": "f1", "candidates": N}
    notes: Sequence[str] = field(default_factory=tuple)

    @property
    def overall(self) -> Confusion:
        """Every subset's counts pooled."""
        return reduce(lambda total, row: total + row.confusion, self.subsets, Confusion())

    def title(self) -> str:
        """What was evaluated on which frames."""
        search = ""
        if self.grid is not None:
            search = (
                f", parameters chosen per subset by {self.grid['select']} on the {self.grid['search']} split "
                f"({self.grid['candidates']} candidates)"
            )
        return f"{self.method.upper()} on {self.build}, {self.frames}{search}"

    def to_json(self) -> dict[str, Any]:
        """JSON form: counts, scores rounded to six decimals."""
        return {
            "build": self.build,
            "method": self.method,
            "frames": self.frames,
            "against": self.against.to_json(),
            "grid": None if self.grid is None else dict(self.grid),
            "subsets": [_row_json(row) for row in self.subsets],
            "overall": _confusion_json(self.overall),
            "notes": list(self.notes),
        }

    def render(self, form: str) -> str:
        """The report as ``table``, ``markdown`` or ``json`` text."""
        if form == "json":
            return json.dumps(self.to_json(), indent=2, sort_keys=True)
        lines = [self.title(), self.against.describe(), *self.notes]
        columns, constant = _param_columns(self.method, self.subsets)
        if constant:
            lines.append("parameters: " + " ".join(f"{name}={_value(value)}" for name, value in constant.items()))
        table = _markdown(self, columns) if form == "markdown" else _plain(self, columns)
        return "\n".join([*lines, "", *table])


def _confusion_json(confusion: Confusion) -> dict[str, Any]:
    scores = {name: None if value is None else round(value, 6) for name, value in confusion.scores().items()}
    return {"points": confusion.points, "dust": confusion.dust, **confusion.counts(), **scores}


def _row_json(row: SubsetResult) -> dict[str, Any]:
    values = {"name": row.name, "params": dict(row.params), "frames": row.frames, **_confusion_json(row.confusion)}
    if row.search is not None:
        values["search"] = {"frames": row.search_frames, **_confusion_json(row.search)}
    return values


def _param_columns(method: str, rows: Sequence[SubsetResult]) -> tuple[list[str], dict[str, Any]]:
    """Parameters shown per row (the grid's axes and any that differ), and those the same everywhere."""
    names = list(rows[0].params) if rows else []
    varying = [name for name in names if name in GRIDS[method] or len({row.params[name] for row in rows}) > 1]
    constant = {name: rows[0].params[name] for name in names if name not in varying}
    return varying, constant


def _value(value: Any) -> str:
    return format(value, "g") if isinstance(value, float) else str(value)


def _score(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _markdown(report: Report, columns: Sequence[str]) -> list[str]:
    header = ["Subset", *(PARAM_TITLES.get(name, name) for name in columns), *SCORE_TITLES.values()]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    rows = [(row.name, row.params, row.confusion) for row in report.subsets]
    for name, params, confusion in [*rows, ("overall", {}, report.overall)]:
        cells = [name, *(_value(params[column]) if column in params else "" for column in columns)]
        cells += [_score(value) for value in confusion.scores().values()]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _plain(report: Report, columns: Sequence[str]) -> list[str]:
    header = ["subset", "frames", "points", "dust %", *SCORE_NAMES, *columns]
    rows = [(row.name, row.frames, row.params, row.confusion) for row in report.subsets]
    frames = sum(row.frames for row in report.subsets)
    body = []
    for name, count, params, confusion in [*rows, ("overall", frames, {}, report.overall)]:
        share = f"{100 * confusion.dust / confusion.points:.1f}" if confusion.points else "-"
        cells = [name, f"{count:,}", f"{confusion.points:,}", share]
        cells += [_score(value) for value in confusion.scores().values()]
        body.append(cells + [_value(params[column]) if column in params else "" for column in columns])
    widths = [max(len(line[index]) for line in [header, *body]) for index in range(len(header))]
    return [
        "  ".join(
            cell.ljust(width) if index == 0 else cell.rjust(width)
            for index, (cell, width) in enumerate(zip(line, widths, strict=True))
        ).rstrip()
        for line in [header, *body]
    ]
