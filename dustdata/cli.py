"""Command-line interface: thin click commands over the library."""

from __future__ import annotations

import gc
import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import click

from dustdata import __version__
from dustdata.errors import DustdataError

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

#: Exit codes: 1 when a build made some recordings and failed others, 2 for bad input (and builds
#: where every recording failed), 130 when interrupted.
EXIT_SOME_FAILED = 1
EXIT_BAD_INPUT = 2
#: ``dustdata evaluate`` choices, listed here to keep start-up fast (tests check them against the library).
_METHODS = ("ror", "sor", "dror", "lior", "lidror", "prelabel")
_SELECT = ("f1", "accuracy", "iou", "precision", "recall")

_BAG_OPTIONS = (
    click.option("--points-topic", help="ROS bag: PointCloud2 or lidar packet topic (default: detected)"),
    click.option("--second-return-topic", help="ROS bag: second-return cloud topic (default: <points>2)"),
    click.option("--odometry-topic", help="ROS bag: Odometry topic or /tf; 'none' ignores odometry"),
    click.option("--time-source", type=click.Choice(["header", "receive"]), help="ROS bag: stamps or receive time"),
    click.option("--strict", is_flag=True, default=None, help="ROS bag: fail on frames outside the odometry"),
    click.option("--deskew", is_flag=True, default=None, help="ROS bag: motion-compensate each sweep"),
)


def _bag_options(command: Callable[..., None]) -> Callable[..., None]:
    """Add the ROS bag options; they arrive as keyword options for ``open_source`` (None = default)."""
    for option in reversed(_BAG_OPTIONS):
        command = option(command)
    return command


@click.group()
@click.version_option(__version__, prog_name="dustdata")
def cli() -> None:
    """Turn dusty LiDAR recordings into labeled, versioned datasets."""


_META = click.option(
    "--meta",
    type=click.Path(path_type=Path),
    multiple=True,
    help="Ouster metadata JSON, once per sensor of the capture (default: PATH with .json)",
)
_SENSOR = click.option("--sensor", metavar="SN", help="Ouster capture: the serial of the sensor to read")


@cli.command()
@click.argument("path", type=click.Path(path_type=Path))
@_META
@_SENSOR
@_bag_options
def info(path: Path, meta: tuple[Path, ...], sensor: str | None, **bag_options: Any) -> None:
    """Print what a recording holds: each sensor's profile, mode, sweeps, duration, packets."""
    from dustdata.sources import open_source  # noqa: PLC0415 - keep start-up fast
    from dustdata.sources.rosbag.topics import NoLidarError  # noqa: PLC0415

    try:
        click.echo(open_source(path, meta=list(meta) or None, sensor=sensor, **bag_options).describe())
    except NoLidarError:
        # Nothing to ingest, but a bag's topics are still worth listing.
        from dustdata.sources.rosbag.describe import describe_topics  # noqa: PLC0415

        click.echo(describe_topics(path))


@cli.command()
@click.argument("path", type=click.Path(path_type=Path))
@_META
@_SENSOR
@click.option("--out", required=True, type=click.Path(path_type=Path), help="store directory to create")
@click.option("--name", help="recording name (default: file stem)")
@click.option("--partial", is_flag=True, help="keep partial first/last sweeps")
@_bag_options
def ingest(
    path: Path,
    meta: tuple[Path, ...],
    sensor: str | None,
    out: Path,
    name: str | None,
    partial: bool,
    **bag_options: Any,
) -> None:
    """Write a one-recording store: every return with range > 0, both echoes (of one sensor of a capture)."""
    from dustdata.build.ingest import ingest_recording  # noqa: PLC0415

    summary = ingest_recording(
        path, out, meta=list(meta) or None, name=name, keep_partial=partial, sensor=sensor, **bag_options
    )
    click.echo(summary.describe())


@cli.command()
@click.argument("config", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="dataset directory (created or updated)")
@click.option("--jobs", type=click.IntRange(min=1), help="parallel recordings (default: cores)")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--ray-address", help="Ray cluster address (default: start a local Ray instance)")
@click.option("--force", is_flag=True, help="rebuild recordings even when they are up to date")
@click.option("--keep-going/--fail-fast", default=True, show_default=True, help="go on after a failed recording")
def build(
    config: Path, out: Path, *, jobs: int | None, executor: str, ray_address: str | None, force: bool, keep_going: bool
) -> None:
    """Build the labeled dataset CONFIG describes into OUT, its split manifests and its [exports]."""
    from dustdata.build import STATE_DIR  # noqa: PLC0415
    from dustdata.build.executors import start_fork_server  # noqa: PLC0415 - light, before the heavy imports

    # a first or forced build runs every recording in the pool: its imports run beside the ones below
    start_fork_server(jobs, executor, every_recording=force or not (out / STATE_DIR).is_dir())
    from dustdata.build.executors import end_fork_server  # noqa: PLC0415
    from dustdata.build.pipeline import build_dataset  # noqa: PLC0415
    from dustdata.views.exports import EXPORTERS  # noqa: PLC0415

    try:
        result = build_dataset(
            config,
            out,
            jobs=jobs,
            executor=executor,
            ray_address=ray_address,
            force=force,
            fail_fast=not keep_going,
            exporters=EXPORTERS,
        )
    finally:
        end_fork_server()  # this command runs no other pool: not kept for its teardown
    click.echo(result.describe())
    if not result.ok:
        for outcome in result.failed:
            click.echo(f"dustdata: error: {out}: recording {outcome.name}: {outcome.error}", err=True)
        usable = any(outcome.included for outcome in result.outcomes)
        # the dataset holds recordings (built, up to date or kept stale): exit 1; none: exit 2, like bad input
        raise click.exceptions.Exit(EXIT_SOME_FAILED if usable else EXIT_BAD_INPUT)


@cli.command()
@click.argument("build_dir", metavar="BUILD", type=click.Path(path_type=Path))
def check(build_dir: Path) -> None:
    """Verify every file of the built dataset BUILD against its recorded checksum; rebuild nothing.

    Exit 0 when every file is intact, 1 when any is damaged or missing (one line each), 2 when BUILD is no build.
    """
    from dustdata.build.check import check_build  # noqa: PLC0415

    result = check_build(build_dir)
    click.echo(result.describe())
    if not result.ok:
        click.echo(f"dustdata: error: {len(result.damage)} damaged or missing file(s) in {build_dir}", err=True)
        raise click.exceptions.Exit(1)


@cli.group()
def export() -> None:
    """Write a built dataset in a layout that training code reads."""


@export.command("s3dis")
@click.argument("build_dir", metavar="BUILD", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="export folder (created or replaced)")
@click.option(
    "--areas",
    type=click.Choice(["subset", "split"]),
    default="subset",
    show_default=True,
    help="Area_k = k-th subset, or Area_1/2/3 = train/val/test of the split lists",
)
def export_s3dis(build_dir: Path, out: Path, areas: str) -> None:
    """Write BUILD in the S3DIS layout: one room per frame, annotations dust and nondust."""
    from dustdata.views.s3dis import write_s3dis  # noqa: PLC0415

    click.echo(write_s3dis(build_dir, out, areas=areas).describe())


@export.command("kitti")
@click.argument("build_dir", metavar="BUILD", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="export folder (created or replaced)")
def export_kitti(build_dir: Path, out: Path) -> None:
    """Write BUILD in the SemanticKITTI layout: sequences of .bin scans and .label files."""
    from dustdata.views.kitti import write_kitti  # noqa: PLC0415

    click.echo(write_kitti(build_dir, out).describe())


@cli.command()
@click.argument("build_dir", metavar="BUILD", type=click.Path(path_type=Path))
@click.option("--method", required=True, type=click.Choice(_METHODS, case_sensitive=False), help="dust filter")
@click.option("--param", "params", multiple=True, metavar="KEY=VALUE", help="a method parameter (repeatable)")
@click.option("--grid", is_flag=True, help="choose parameters per subset on the val split, report on test")
@click.option("--split", type=click.Choice(["train", "val", "test"]), help="score only this split (default: all)")
@click.option("--against", type=click.Choice(["labels", "truth"]), default="labels", show_default=True)
@click.option("--config", type=click.Path(path_type=Path), help="dataset config naming the truth (--against truth)")
@click.option("--select", type=click.Choice(_SELECT), default="f1", show_default=True, help="--grid: best by")
@click.option("--format", "form", type=click.Choice(["table", "markdown", "json"]), default="table", show_default=True)
def evaluate(build_dir: Path, method: str, params: tuple[str, ...], form: str, **options: Any) -> None:
    """Score a dust filter on the built dataset BUILD, per subset, with the UCHILE-Dust metrics."""
    from dustdata.evaluate.grid import parse_params  # noqa: PLC0415
    from dustdata.evaluate.run import EvaluateOptions, evaluate_build  # noqa: PLC0415

    try:
        values = parse_params(method.lower(), params)
    except ValueError as error:
        raise click.BadParameter(str(error), param_hint="--param") from None
    report = evaluate_build(build_dir, EvaluateOptions(method.lower(), values, **options))
    click.echo(report.render(form))


@cli.command()
@click.argument("build_dir", metavar="BUILD", type=click.Path(path_type=Path))
@click.option("--config", type=click.Path(path_type=Path), help="targets and [splits] from CONFIG (default: as before)")
@click.option("--granularity", type=click.Choice(["recording", "segment"]), help="override [splits] granularity")
@click.option("--segment-s", type=click.FloatRange(0, min_open=True), help="override [splits] segment_s")
@click.option("--guard-s", type=click.FloatRange(0), help="override [splits] guard_s")
def split(
    build_dir: Path, config: Path | None, granularity: str | None, segment_s: float | None, guard_s: float | None
) -> None:
    """Assign BUILD's point clouds to train/val/test (BUILD/splits/), checked for leakage.

    Without --config, the split is made again with the targets and settings BUILD/splits/splits.json records.
    """
    from dustdata.build.pipeline import split_dataset  # noqa: PLC0415
    from dustdata.dataset.splits import splits_document  # noqa: PLC0415
    from dustdata.dataset.stats import describe_splits  # noqa: PLC0415

    splits = split_dataset(build_dir, config, granularity=granularity, segment_s=segment_s, guard_s=guard_s)
    click.echo(describe_splits(splits_document(splits)))


@cli.command()
@click.argument("build_dir", metavar="BUILD", type=click.Path(path_type=Path))
@click.option(
    "--format", "output_format", type=click.Choice(["table", "markdown", "json"]), default="table", show_default=True
)
def stats(build_dir: Path, output_format: str) -> None:
    """Print UCHILE-Dust's Table 3 for BUILD: recordings, point clouds, points, % dust, format, split per subset."""
    from dustdata.dataset.stats import build_stats, render  # noqa: PLC0415

    click.echo(render(build_stats(build_dir), output_format))


@export.command("parquet")
@click.argument("build_dir", metavar="BUILD", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="export folder (created or updated)")
@click.option("--shard-points", type=click.IntRange(min=1), help="points per data file at most (default 2**24)")
def export_parquet(build_dir: Path, out: Path, shard_points: int | None) -> None:
    """Hugging Face layout (data/{train,validation,test}-*.parquet), one row per point cloud."""
    from dustdata.views.parquet import write_parquet  # noqa: PLC0415

    options = {} if shard_points is None else {"shard_points": shard_points}
    click.echo(str(write_parquet(build_dir, out, **options)))


@cli.command()
@click.argument("build_dir", metavar="BUILD", type=click.Path(path_type=Path))
@click.option("--version", "version", required=True, metavar="X.Y.Z", help="the release's version")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="release folder (created or replaced)")
@click.option("--config", type=click.Path(path_type=Path), help="BUILD's config: citation, subset descriptions")
@click.option("--previous", type=click.Path(path_type=Path), help="the previous release: CHANGELOG.md, version rule")
@click.option("--preview", type=click.IntRange(min=0), default=0, show_default=True, help="frames per subset, preview/")
def release(build_dir: Path, version: str, out: Path, config: Path | None, previous: Path | None, preview: int) -> None:
    """Write a versioned, verifiable release of BUILD: data/, splits/, s3dis/, card, croissant.json, SHA256SUMS."""
    from dustdata.views.release.assemble import ReleaseRequest, make_release  # noqa: PLC0415

    click.echo(make_release(build_dir, out, ReleaseRequest(version, config, previous, preview)).describe())


@cli.command()
@click.argument("release_dir", metavar="DIR", type=click.Path(path_type=Path))
def verify(release_dir: Path) -> None:
    """Check a release: checksums, no file missing or unlisted, schemas, splits, the card's counts.

    Exit 0 when all agree, 1 naming every mismatch, 2 when DIR is no release folder.
    """
    from dustdata.views.release.verify import verify_release  # noqa: PLC0415

    result = verify_release(release_dir)
    click.echo(result.describe())
    if not result.ok:
        click.echo(f"dustdata: error: {len(result.problems)} problem(s) in {release_dir}", err=True)
        raise click.exceptions.Exit(1)


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--preset",
    default="uchile-mini",
    show_default=True,
    help="uchile-mini, uchile-full-scale, uchile-confounders or uchile-confounders-dense",
)
@click.option("--seed", type=int, default=0, show_default=True, help="same seed, same bytes")
@click.option("--scale", type=click.FloatRange(0, 1, min_open=True), default=1.0, help="share of each recording")
def simulate(out: Path, preset: str, seed: int, scale: float) -> None:
    """Simulate dusty recordings with ground truth and their dataset.toml into OUT."""
    from dustdata.simulate.writer import simulate as run_simulation  # noqa: PLC0415

    def progress(recording: Any) -> None:
        click.echo(f"  {recording.name}: {recording.sweeps} sweeps, {recording.dust_share:.1%} dust", err=True)

    click.echo(run_simulation(out, preset=preset, seed=seed, scale=scale, progress=progress).describe())


@cli.group()
def labelcloud() -> None:
    """Correct pre-labels point by point in labelCloud: export a project, import it back."""


@labelcloud.command("export")
@click.argument("build", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="project folder (created or replaced)")
@click.option("--recording", "recordings", multiple=True, help="recording to export (repeatable; default all)")
@click.option("--frames", help="python slice over each recording's built frames, e.g. 0:20")
@click.option("--review", type=int, help="only the N frames most likely to need a correction")
@click.option("--format", "cloud_format", type=click.Choice(["bin", "pcd"]), default="bin", show_default=True)
def labelcloud_export(
    build: Path, out: Path, recordings: tuple[str, ...], frames: str | None, review: int | None, cloud_format: str
) -> None:
    """Write BUILD's frames as a labelCloud project in OUT (start labelCloud in OUT)."""
    from dustdata.views.labelcloud.export import ExportRequest, export_project  # noqa: PLC0415

    request = ExportRequest(recordings, frames, review, cloud_format)
    click.echo(export_project(build, out, request).describe())


@labelcloud.command("import")
@click.argument("build", type=click.Path(path_type=Path))
@click.argument("project", type=click.Path(path_type=Path))
@click.option("--dry-run", is_flag=True, help="check and report, write nothing")
@click.option("--annotator", help="who corrected the labels (default: the login name)")
def labelcloud_import(build: Path, project: Path, *, dry_run: bool, annotator: str | None) -> None:
    """Check PROJECT against BUILD and write its labels into BUILD's manual-label layer."""
    from dustdata.views.labelcloud.imports import import_project  # noqa: PLC0415

    click.echo(import_project(build, project, dry_run=dry_run, annotator=annotator).describe())


@labelcloud.command("propagate")
@click.argument("build", type=click.Path(path_type=Path))
@click.option("--recording", required=True, help="a recording of a static sensor")
@click.option("--frames", help="python slice over the built frames to change (default all)")
@click.option("--tolerance-m", type=float, default=0.05, show_default=True, help="range agreement, metres")
def labelcloud_propagate(build: Path, recording: str, frames: str | None, tolerance_m: float) -> None:
    """Apply a static recording's corrections to the same pixels of its other frames."""
    from dustdata.views.labelcloud.propagate import propagate_labels  # noqa: PLC0415

    click.echo(propagate_labels(build, recording, frames=frames, tolerance_m=tolerance_m).describe())


@cli.group()
def labels() -> None:
    """The manual-label layer of a build: what was written into it, and taking it back."""


@labels.command("log")
@click.argument("build", type=click.Path(path_type=Path))
def labels_log(build: Path) -> None:
    """List the label sets of BUILD (imports, propagations, other files), oldest first."""
    from dustdata.dataset.label_log import describe_log  # noqa: PLC0415

    click.echo(describe_log(build))


@labels.command("revert")
@click.argument("build", type=click.Path(path_type=Path))
@click.argument("set_id", metavar="IMPORT_ID")
def labels_revert(build: Path, set_id: str) -> None:
    """Take back one label set (its files move to labels/reverted/); rebuild to apply."""
    from dustdata.dataset.label_log import revert_label_set  # noqa: PLC0415

    entry = revert_label_set(build, set_id)
    click.echo(
        f"reverted {entry.kind} {entry.id} ({entry.rows} points, {', '.join(entry.recordings)}); run dustdata build"
    )


def _frame_slice(_context: click.Context, _parameter: click.Parameter, value: str | None) -> slice | None:
    from dustdata.steps.extract import parse_frame_slice  # noqa: PLC0415

    try:
        return None if value is None else parse_frame_slice(value)
    except ValueError as error:
        raise click.BadParameter(str(error)) from error


@cli.command()
@click.argument("build", type=click.Path(path_type=Path))
@click.option("--recording", "recordings", multiple=True, help="recording to show (repeatable; default: all)")
@click.option("--frames", callback=_frame_slice, help="dataset frames to show, python slice syntax (e.g. 0:100)")
@click.option("--out", type=click.Path(path_type=Path), help="write a Rerun file FILE.rrd")
@click.option("--spawn", is_flag=True, help="stream to a new Rerun viewer")
@click.option("--serve", is_flag=True, help="serve over gRPC for `rerun --connect` until Ctrl-C")
def qa(
    build: Path, recordings: tuple[str, ...], frames: slice | None, out: Path | None, spawn: bool, serve: bool
) -> None:
    """Show a build in Rerun: points by class, range images, reference model, series per frame."""
    if [out is not None, spawn, serve].count(True) != 1:
        raise click.UsageError("give exactly one of --out FILE.rrd, --spawn, --serve")
    from dustdata.views.rerun import qa as rerun_qa  # noqa: PLC0415
    from dustdata.views.rerun.selection import select  # noqa: PLC0415

    selection = select(build, recordings, frames)
    if serve:
        rerun_qa.serve(selection, lambda line: click.echo(line, err=True))
        return
    summary = rerun_qa.write_rrd(selection, out) if out is not None else rerun_qa.spawn_viewer(selection)
    click.echo(summary.describe())


def _one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: TextIO | None = None,
    line: str | None = None,
) -> None:
    del category, filename, lineno, file, line
    click.echo(f"dustdata: warning: {message}", err=True)


def run(command: click.Command, argv: Sequence[str] | None, prog_name: str) -> None:
    """Run a click command: bad input becomes one line on stderr and exit code 2."""
    warnings.showwarning = _one_line_warning
    try:
        status = command.main(args=argv, standalone_mode=False, prog_name=prog_name)
    except DustdataError as error:
        click.echo(f"{prog_name}: error: {error}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    except OSError as error:
        # the system said no (disk full, permissions) where no DustdataError named the file
        where = f"{error.filename}: " if error.filename else ""
        click.echo(f"{prog_name}: error: {where}{error.strerror or error}", err=True)
        sys.exit(EXIT_SOME_FAILED)
    except click.exceptions.Abort:
        click.echo(f"{prog_name}: aborted", err=True)
        sys.exit(130)
    except click.ClickException as error:
        error.show()
        sys.exit(error.exit_code)
    # Commands signal failure by raising click.exceptions.Exit(code), returned here.
    sys.exit(status if isinstance(status, int) else 0)


def main(argv: Sequence[str] | None = None) -> None:
    """The ``dustdata`` entry point; ``argv`` None: this process's own command line, which it exits after."""
    try:
        run(cli, argv, "dustdata")
    finally:
        if argv is None:
            # The process exits next: its objects go to the collector's permanent generation, which
            # spares the interpreter's last collection (0.04-0.05 s with numpy and pyarrow loaded,
            # the process still holding the command's output). Their memory goes with the process.
            gc.freeze()


if __name__ == "__main__":
    main()
