"""Pre-label quality on the simulator's confounders: per subset and per recording.

Simulates a preset (default ``uchile-confounders``: per subset one recording
with people walking, a person walking in and standing, dark and bright
clothing and a dark cart, and one with dust next to walls and floors; seed
fixed; ``uchile-confounders-dense``: the same with dense plumes, whose beams
can echo twice in the dust), builds it and prints, against the ground truth,

- dust precision and recall,
- the share of confounder returns (solid objects absent from the reference:
  people, carts, vehicles) pre-labeled dust,
- the share of points an annotator must change (wrong pre-labels, and dust
  left unlabeled).

``--set key=value`` (repeatable) adds to the config's ``[defaults]``
``prelabel`` table, e.g. to switch a cue off for the ablation in
docs/prelabel.md. The simulation is kept in ``--work`` and reused by later
runs with the same preset and seed. Prints figures; asserts nothing.

Usage: .venv/bin/python benchmarks/prelabel.py [--preset NAME] [--seed N] [--set key=value ...]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from dustdata.build.pipeline import build_dataset
from dustdata.simulate.writer import simulate

if TYPE_CHECKING:
    from dustdata.dataset.manifest import TruthCounts


def _cell(value: float | None) -> str:
    return "   n/a" if value is None else f"{value:6.3f}"


def _percent(value: float | None) -> str:
    return "    n/a" if value is None else f"{value:7.2%}"


def _row(name: str, truth: TruthCounts | None) -> str:
    if truth is None:
        return f"{name:16s} (no ground truth)"
    return (
        f"{name:16s} {_cell(truth.precision)} {_cell(truth.recall)} "
        f"{_percent(truth.confounder_share)} {_percent(truth.change_share)} {truth.confounder_points or 0:11,d}"
    )


def configured(sim: Path, overrides: list[str]) -> Path:
    """The simulation's dataset config with ``overrides`` in the defaults' ``prelabel`` table."""
    config = sim / "dataset.toml"
    if not overrides:
        return config
    table = "prelabel = { " + ", ".join(overrides) + " }"
    text = config.read_text(encoding="utf-8").replace('echoes = "merge"\n', f'echoes = "merge"\n{table}\n', 1)
    changed = sim / "dataset-ablation.toml"
    changed.write_text(text, encoding="utf-8")
    return changed


def main() -> None:
    """Simulate (or reuse), build, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="uchile-confounders")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="prelabel key=value (TOML)")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "dustdata-prelabel-bench")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", message=".*cannot fill every split")  # two recordings per subset
    sim = args.work / f"{args.preset}-seed{args.seed}"
    if not (sim / "dataset.toml").is_file():
        started = time.monotonic()
        simulate(sim, preset=args.preset, seed=args.seed)
        print(f"simulated {args.preset} (seed {args.seed}) in {time.monotonic() - started:.1f} s into {sim}")
    out = args.work / "build"
    shutil.rmtree(out, ignore_errors=True)
    started = time.monotonic()
    result = build_dataset(configured(sim, args.overrides), out, jobs=args.jobs)
    if not result.ok:
        raise SystemExit(result.describe())
    print(f"built in {time.monotonic() - started:.1f} s; prelabel overrides: {', '.join(args.overrides) or 'none'}")
    header = f"{'':16s} {'prec':>6s} {'recall':>6s} {'solid->dust':>7s} {'changes':>7s} {'solid returns':>11s}"
    print(header)
    by_subset: dict[str, TruthCounts] = {}
    for summary in result.summaries:
        print(_row(summary.name, summary.truth))
        if summary.truth is not None:
            previous = by_subset.get(summary.subset)
            by_subset[summary.subset] = summary.truth if previous is None else previous.merged(summary.truth)
    print(header)
    for name, truth in by_subset.items():
        print(_row(name, truth))


if __name__ == "__main__":
    main()
