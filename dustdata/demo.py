"""``make demo``: simulate ``uchile-mini`` into a fresh folder and run the longest chain that exists.

``python -m dustdata.demo --out demo-out`` writes ``OUT/sim`` (raw recordings,
ground truth, ``dataset.toml``) and then builds the dataset into
``OUT/dataset`` with :func:`dustdata.build.build_dataset`. It ends with a
per-subset summary.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import click

from dustdata.errors import DustdataError
from dustdata.files import claim_folder

if TYPE_CHECKING:
    from dustdata.simulate.writer import RecordingReport, SimulationReport

#: What the demo writes into OUT; a rerun replaces these (the old ``.dustdata-demo`` marker and ``store``
#: are what earlier demos wrote) and nothing else.
DEMO_ENTRIES = (".dustdata-demo", "sim", "dataset", "store", "exports", "qa.rrd", "release")
#: The QA file shows this many frames of the first recording: a look, not the whole demo (~0.65 MB a frame).
QA_FRAMES = 40


def fresh_folder(out: Path) -> None:
    """Make ``out`` the demo's folder with none of an earlier demo's outputs; refuse any other folder."""
    claim_folder(out, "demo", adopt=lambda folder: {entry.name for entry in folder.iterdir()} <= set(DEMO_ENTRIES))
    for name in DEMO_ENTRIES:
        entry = out / name
        if entry.is_dir():
            shutil.rmtree(entry)
        elif entry.exists():
            entry.unlink()


def _print_recording(report: RecordingReport) -> None:
    role = "reference" if report.clean else f"dust {report.dust_share:6.2%}"
    click.echo(
        f"  {report.name:12s} {report.sweeps:4d} sweeps {report.returns:10,d} returns  {role}  ({report.seconds:.1f} s)"
    )


def _build(config: Path, out: Path) -> str:
    """Build the simulated dataset; its per-subset table and the confounder line."""
    from dustdata.build.pipeline import build_dataset  # noqa: PLC0415 - heavy, after argument parsing
    from dustdata.dataset.manifest import subset_summaries  # noqa: PLC0415 - with the build

    result = build_dataset(config, out)
    if not result.ok:
        click.echo(result.describe())
        raise DustdataError(f"{out}: the build failed for {len(result.failed)} recording(s)")
    shares = []
    for subset in subset_summaries(result.config, result.summaries):
        share = None if subset.truth is None else subset.truth.confounder_share
        shares.append(f"{subset.name} {'n/a' if share is None else f'{share:.1%}'}")
    return result.describe() + "\nsolid-object (people, carts) returns labeled dust: " + ", ".join(shares)


def _outputs(dataset: Path, config: Path, out: Path) -> None:
    """What users do with a build: check it, Table 3, the training exports, a QA file; one line each."""
    from dustdata.build.check import check_build  # noqa: PLC0415 - heavy, after argument parsing
    from dustdata.dataset.stats import build_stats, render  # noqa: PLC0415
    from dustdata.dataset.store import read_frames  # noqa: PLC0415
    from dustdata.views.exports import EXPORTERS  # noqa: PLC0415
    from dustdata.views.rerun.qa import write_rrd  # noqa: PLC0415
    from dustdata.views.rerun.selection import select  # noqa: PLC0415

    check = check_build(dataset)
    if not check.ok:
        raise DustdataError(f"{dataset}: dustdata check found {len(check.damage)} damaged file(s)")
    click.echo(f"check: {dataset}: every file matches its checksum")
    click.echo(render(build_stats(dataset), "markdown"))
    for name, writer in EXPORTERS.items():
        started = time.monotonic()
        summary = writer(dataset, out / "exports" / name)
        click.echo(f"export {name}: {out / 'exports' / name} ({time.monotonic() - started:.1f} s) {summary}")
    first = str(read_frames(dataset).column("recording")[0])
    qa = write_rrd(select(dataset, (first,), slice(0, QA_FRAMES)), out / "qa.rrd")
    click.echo(f"qa: {qa.describe()}")
    _release(dataset, config, out / "release")


def _release(dataset: Path, config: Path, out: Path) -> None:
    """A versioned release of the build, then ``dustdata verify`` of it: one line each."""
    from dustdata.views.release.assemble import ReleaseRequest, make_release  # noqa: PLC0415
    from dustdata.views.release.verify import verify_release  # noqa: PLC0415

    started = time.monotonic()
    released = make_release(dataset, out, ReleaseRequest("1.0.0", config, None, 0))
    click.echo(f"release ({time.monotonic() - started:.1f} s): {released.describe()}")
    report = verify_release(out)
    if not report.ok:
        raise DustdataError(f"{out}: dustdata verify found problems:\n{report.describe()}")
    click.echo(f"verify: {out}: every checksum, listing, schema, split and card count agrees")


def subset_table(report: SimulationReport) -> str:
    """Per-subset summary of the simulated ground truth."""
    lines = [f"{'subset':12s} {'recordings':>10s} {'sweeps':>7s} {'returns':>12s} {'true dust':>9s}"]
    for name, row in report.subsets().items():
        lines.append(
            f"{name:12s} {int(row['recordings']):10d} {int(row['sweeps']):7d} {int(row['returns']):12,d} "
            f"{row['dust_share']:9.2%}"
        )
    return "\n".join(lines)


def run_demo(out: Path, *, seed: int = 0, preset: str = "uchile-mini", scale: float = 1.0) -> None:
    """Simulate, build, then print the per-subset summary."""
    from dustdata.simulate.writer import simulate  # noqa: PLC0415 - heavy, after argument parsing

    started = time.monotonic()
    fresh_folder(out)
    sim = out / "sim"
    click.echo(f"simulating {preset} (seed {seed}) into {sim}")
    report = simulate(sim, preset=preset, seed=seed, scale=scale, progress=_print_recording)
    simulated = time.monotonic()
    click.echo(f"simulated in {simulated - started:.1f} s")
    click.echo(_build(sim / "dataset.toml", out / "dataset"))
    click.echo(f"processed in {time.monotonic() - simulated:.1f} s")
    _outputs(out / "dataset", sim / "dataset.toml", out)
    click.echo("")
    click.echo("simulated ground truth per subset (all sweeps, lead-ins included):")
    click.echo(subset_table(report))
    click.echo(f"demo done in {time.monotonic() - started:.1f} s: {out}")


@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("demo-out"), show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--preset", default="uchile-mini", show_default=True)
@click.option("--scale", type=click.FloatRange(0, 1, min_open=True), default=1.0, show_default=True)
def demo(out: Path, seed: int, preset: str, scale: float) -> None:
    """Simulate uchile-mini and build it end to end."""
    run_demo(out, seed=seed, preset=preset, scale=scale)


def main() -> None:
    """Entry point: bad input becomes one line on stderr and exit code 2, as for ``dustdata``."""
    from dustdata.cli import run  # noqa: PLC0415 - the CLI module only for its error handling

    run(demo, None, "dustdata demo")


if __name__ == "__main__":
    main()
