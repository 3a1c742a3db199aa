"""Ingest speed, store size and memory, measured as a user meets them: each a whole process.

Builds IP-fragmented OS0-32 dual-return captures by repeating the shared
sweep with advancing frame ids (300 sweeps: 168 MB; 50 sweeps: 28 MB, where
start-up weighs most), then prints for each (asserts nothing):
- headline: the whole ``dustdata ingest`` command (interpreter start, imports,
  decoding, writing the store) against the whole process of ouster-sdk 1.0.1
  decoding the same file with XYZ ($OUSTER_PYTHON), the two alternated (with
  --baseline, a third: another checkout's ``dustdata ingest``, whose store
  must hold the same tables, byte-identical unless the encoding changed),
  best and median wall and CPU seconds of --runs, the ratios from this run;
- beside it, labeled warm: our decode loop alone after a first decode, and
  the SDK's own loop, each timed inside its process;
- the store's size in bytes per point and against the capture's size;
- peak RSS of ingesting a 10 s and a 60 s capture (must not grow with length).

Usage: .venv/bin/python benchmarks/ingest.py [--sweeps 300 50] [--runs 5] [--baseline CHECKOUT] [--no-rss]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from statistics import median
from typing import TYPE_CHECKING

import pyarrow.parquet as pq

if TYPE_CHECKING:
    from collections.abc import Iterator

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

sys.path.insert(0, str(ROOT / "benchmarks"))

from processes import ProcessRun, alternate, best, compile_bytecode, least_cpu, middle, run_process  # noqa: E402

from dustdata.formats.pcap.records import Datagram  # noqa: E402
from dustdata.formats.pcap.write import write_capture  # noqa: E402

from ouster_util import real_packets, stream  # noqa: E402

STEM = "OS-0-32-U1_v2.2.0_1024x10"
META = ROOT.parent / "shared" / "data" / "ouster" / f"{STEM}.json"

SDK_SCRIPT = r"""
import sys, time
from ouster.sdk import core, pcap
from ouster.sdk._bindings.client import FrameBatcher
source = pcap.PcapPacketSource(sys.argv[1], meta=[sys.argv[2]])
info = source.sensor_info[0]
lut = core.XYZLut(info, use_extrinsics=False)
batcher = FrameBatcher(info)
frame = core.LidarFrame(info)
start = time.perf_counter()
sweeps = 0
for _, packet in source:
    if isinstance(packet, core.LidarPacket) and batcher.batch(packet, frame):
        lut(frame.field("RANGE")); lut(frame.field("RANGE2"))
        sweeps += 1
        frame = core.LidarFrame(info)
print(sweeps, time.perf_counter() - start)
"""


def build_capture(path: Path, sweeps: int, mtu: int | None) -> None:
    info, packets = real_packets(STEM)
    period = 100_000_000 // len(packets)

    def datagrams() -> Iterator[Datagram]:
        for block in range(0, sweeps, 100):
            ids = [(block + k) % 65536 for k in range(min(100, sweeps - block))]
            for index, packet in enumerate(stream(info, packets, ids)):
                yield Datagram(1_700_000_000_000_000_000 + (block * len(packets) + index) * period, 7502, 7502, packet)

    write_capture(path, datagrams(), mtu=mtu)


OURS_SCRIPT = r"""
import sys, time
from pathlib import Path
from dustdata.sources.ouster_pcap import PcapSource
meta = Path(sys.argv[2])
warm = PcapSource(meta.with_suffix(".pcap"), meta=meta)  # a first decode before the clock starts
for _ in warm.frames("warm-up", keep_partial=True):
    pass
source = PcapSource(Path(sys.argv[1]), meta=meta)
start = time.perf_counter()
sweeps = points = 0
for frame in source.frames("bench", keep_partial=True):
    sweeps += 1
    points += frame.n_points
print(sweeps, points, time.perf_counter() - start)
"""


def warm_decode(capture: Path) -> float:
    """Seconds of our decode loop alone in a fresh interpreter, after a first decode (of the shared sweep)."""
    result = subprocess.run(
        [sys.executable, "-c", OURS_SCRIPT, str(capture), str(META)], capture_output=True, text=True, check=True
    )
    return float(result.stdout.split()[-1])


def sdk_python() -> Path | None:
    """The interpreter that has ouster-sdk, or ``None``."""
    sdk = Path(os.environ.get("OUSTER_PYTHON", "/work/ouster-venv/bin/python"))
    return sdk if sdk.exists() else None


def ingest_command(capture: Path, out: Path, *, isolated: bool = False) -> list[str]:
    """``dustdata ingest`` of ``capture``; ``isolated``: dustdata from $PYTHONPATH only, never the working directory."""
    python = [sys.executable, "-P"] if isolated else [sys.executable]
    return [*python, "-m", "dustdata", "ingest", str(capture), "--meta", str(META), "--out", str(out)]


def _summary(label: str, runs: list[ProcessRun]) -> str:
    cpu = [run.cpu_s for run in runs]
    return (
        f"  {label:<34}: wall best {best(runs):.2f} s, median {middle(runs):.2f} s; "
        f"CPU best {min(cpu):.2f} s, median {median(cpu):.2f} s (of {len(runs)})"
    )


def headline(capture: Path, tmp: Path, runs: int, baseline: Path | None) -> None:
    """Whole ``dustdata ingest`` against the SDK's whole process (and a baseline checkout), alternated."""
    sdk = sdk_python()
    commands = {"ours": lambda: run_process(ingest_command(capture, tmp / "store"))}
    if sdk is not None:
        commands["sdk"] = lambda: run_process([str(sdk), "-c", SDK_SCRIPT, str(capture), str(META)])
    if baseline is not None:
        env = {**os.environ, "PYTHONPATH": str(baseline)}
        commands["baseline"] = lambda: run_process(
            ingest_command(capture, tmp / "baseline-store", isolated=True), env=env
        )
    results = alternate(commands, runs)
    ours = results["ours"]
    print("cold, whole process (interpreter, imports, decoding, writing the store), alternated:")
    print(_summary("dustdata ingest", ours))
    if baseline is not None:
        print(_summary(f"dustdata ingest at {baseline.name}", results["baseline"]))
        compared = _compare_stores(tmp / "store", tmp / "baseline-store")
        print(f"  stores of this checkout and {baseline.name}: {compared}")
    if sdk is None:
        print("  ouster-sdk: not available (set OUSTER_PYTHON)")
        return
    theirs = results["sdk"]
    print(_summary("ouster-sdk 1.0.1 decode with XYZ", theirs))
    print(
        f"  HEADLINE dustdata / ouster-sdk    : {best(ours) / best(theirs):.2f}x wall (best), "
        f"{middle(ours) / middle(theirs):.2f}x (median); "
        f"{least_cpu(ours) / least_cpu(theirs):.2f}x CPU (best)"
    )
    warm_ours = min(warm_decode(capture) for _ in range(min(runs, 3)))
    warm_sdk = min(_loop_seconds(run) for run in theirs)
    print(
        f"  warm (loop only, in-process)      : dustdata decode+XYZ {warm_ours:.2f} s, "
        f"ouster-sdk {warm_sdk:.2f} s ({warm_ours / warm_sdk:.2f}x); no store written by either"
    )
    size = sum(path.stat().st_size for path in (tmp / "store").rglob("*") if path.is_file())
    points = _store_points(ours[-1])
    print(
        f"  store: {size / 1e6:.0f} MB for {points / 1e6:.2f} M points = {size / points:.1f} B/point, "
        f"{size / capture.stat().st_size:.2f}x the capture"
    )
    print(f"  peak RSS: dustdata ingest {max(run.peak_rss_mib for run in ours):.0f} MiB")


def _same_tree(left: Path, right: Path) -> bool:
    """Whether two directories hold the same files with the same bytes."""
    files = {path.relative_to(left) for path in left.rglob("*") if path.is_file()}
    if files != {path.relative_to(right) for path in right.rglob("*") if path.is_file()}:
        return False
    return all((left / name).read_bytes() == (right / name).read_bytes() for name in files)


def _compare_stores(left: Path, right: Path) -> str:
    """Byte-identical, or (another encoding) the same files holding equal tables, or different."""
    if _same_tree(left, right):
        return "byte-identical"
    files = sorted(path.relative_to(left) for path in left.rglob("*.parquet"))
    if files != sorted(path.relative_to(right) for path in right.rglob("*.parquet")):
        return "DIFFERENT files"
    if all(pq.read_table(left / name).equals(pq.read_table(right / name)) for name in files):
        return "bytes differ, every Parquet table equal (values and schema)"
    return "DIFFERENT tables"


def _loop_seconds(run: ProcessRun) -> float:
    return float(run.stdout.split()[-1])


def _store_points(run: ProcessRun) -> int:
    """Points from ``dustdata ingest``'s summary line ("..., N points, ...")."""
    words = run.stdout.replace(",", "").split()
    return int(words[words.index("points") - 1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument(
        "--sweeps",
        type=int,
        nargs="+",
        default=[300, 50],
        help="sweeps of each fragmented capture measured (300: 168 MB; 50: 28 MB, where start-up weighs most)",
    )
    parser.add_argument("--runs", type=int, default=5, help="alternated runs of each command")
    parser.add_argument(
        "--baseline", type=Path, help="another checkout of dustdata to alternate with (its stores must be identical)"
    )
    parser.add_argument("--no-rss", action="store_true", help="skip the 10 s / 60 s peak-RSS comparison")
    args = parser.parse_args()
    for checkout in (ROOT, *([args.baseline] if args.baseline else [])):
        compile_bytecode(checkout)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for sweeps in args.sweeps:
            work = tmp / f"sweeps-{sweeps}"
            work.mkdir()
            capture = work / "fragmented.pcap"
            build_capture(capture, sweeps, 1500)
            os.sync()  # the capture's write-back would slow whichever command comes first
            print(f"capture: {capture.stat().st_size / 1e6:.0f} MB, {sweeps} sweeps, IP-fragmented (MTU 1500)")
            headline(capture, work, args.runs, args.baseline)
            shutil.rmtree(work)
        if not args.no_rss:
            peak_rss(tmp)


def peak_rss(tmp: Path) -> None:
    """Peak RSS of ingesting a 10 s and a 60 s capture: it must not grow with the length."""
    peaks = {}
    for seconds in (10, 60):
        path = tmp / f"rss-{seconds}.pcap"
        build_capture(path, seconds * 10, 1500)
        peaks[seconds] = run_process(ingest_command(path, tmp / f"rss-{seconds}")).peak_rss_mib
        path.unlink()
    ratio = peaks[60] / peaks[10]
    print(f"peak RSS dustdata ingest: 10 s {peaks[10]:.0f} MiB, 60 s {peaks[60]:.0f} MiB ({ratio:.2f}x)")


if __name__ == "__main__":
    main()
