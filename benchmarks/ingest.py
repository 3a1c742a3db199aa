"""Ingest speed and memory: decode a >= 100 MB Ouster capture, write the store.

Builds the capture by repeating the shared OS0-32 dual-return sweep with
advancing frame ids, then prints (not asserts):
- sweeps/s decoding to Frames with XYZ (ours), next to ouster-sdk 1.0.1 reading
  the same file with its XYZ look-up table when /work/ouster-venv (or
  $OUSTER_PYTHON) has it: each in a fresh interpreter, the two alternated,
  best of --runs runs each, as the machine's speed drifts from run to run;
- points/s writing the Parquet store;
- peak RSS of ingesting a short and a long capture (must not grow with length).

Usage: .venv/bin/python benchmarks/ingest.py [--mb 100] [--runs 3]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Iterator

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from dustdata.dataset.store import RecordingWriter, new_store, write_frames  # noqa: E402
from dustdata.formats.pcap.records import Datagram  # noqa: E402
from dustdata.formats.pcap.write import write_capture  # noqa: E402
from dustdata.sources.ouster_frames import frames_from_packets  # noqa: E402
from dustdata.sources.ouster_pcap import PcapSource  # noqa: E402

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
warm = PcapSource(meta.with_suffix(".pcap"), meta=meta)  # kernels loaded before the clock starts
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


def warm_up() -> float:
    """Decode the shared one-sweep capture once: compiles the kernels, or loads them from numba's cache."""
    start = time.perf_counter()
    source = PcapSource(META.with_suffix(".pcap"), meta=META)
    for _ in source.frames("warm-up", keep_partial=True):
        pass
    return time.perf_counter() - start


def decode_rate(capture: Path) -> tuple[int, float, int]:
    """(sweeps, seconds, points) of one decode in a fresh interpreter, as the SDK's is timed."""
    result = subprocess.run(
        [sys.executable, "-c", OURS_SCRIPT, str(capture), str(META)], capture_output=True, text=True, check=True
    )
    sweeps, points, seconds = result.stdout.split()[-3:]
    return int(sweeps), float(seconds), int(points)


def sdk_decode_rate(capture: Path) -> float | str:
    """ouster-sdk's sweeps/s, or why there is none."""
    sdk = Path(os.environ.get("OUSTER_PYTHON", "/work/ouster-venv/bin/python"))
    if not sdk.exists():
        return "not available (set OUSTER_PYTHON)"
    result = subprocess.run(
        [str(sdk), "-c", SDK_SCRIPT, str(capture), str(META)], capture_output=True, text=True, check=False
    )
    if result.returncode != 0:
        return f"failed: {result.stderr.strip().splitlines()[-1]}"
    sdk_sweeps, sdk_seconds = result.stdout.split()[-2:]
    return int(sdk_sweeps) / float(sdk_seconds)


def write_rate(capture: Path, out: Path) -> tuple[int, float]:
    source = PcapSource(capture, meta=META)
    frames = list(frames_from_packets(source.info, source.lidar_packets(), "bench"))[:300]
    start = time.perf_counter()
    with new_store(out) as tmp, RecordingWriter(tmp, "bench") as writer:
        for frame in frames:
            writer.add(frame)
        write_frames(tmp, writer.close())
    return sum(f.n_points for f in frames), time.perf_counter() - start


def peak_rss_ingest(capture: Path, out: Path) -> float:
    code = (
        "import resource,sys;from pathlib import Path;from dustdata.build.ingest import ingest_recording;"
        f"ingest_recording(Path({str(capture)!r}), Path({str(out)!r}), meta=Path({str(META)!r}));"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(result.stdout.split()[-1]) / 1024


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--mb", type=float, default=100.0)
    parser.add_argument("--runs", type=int, default=3, help="best of this many decodes, ours and the SDK's")
    args = parser.parse_args()
    sweeps = int(args.mb * 1e6 / (64 * 8490)) + 1
    print(f"first decode (kernels compiled, or loaded from numba's cache): {warm_up():.2f} s, not counted below")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for label, mtu in (("jumbo", None), ("fragmented (MTU 1500)", 1500)):
            capture = tmp / f"big-{mtu}.pcap"
            build_capture(capture, sweeps, mtu)
            size_mb = capture.stat().st_size / 1e6
            os.sync()  # the capture's write-back would slow whichever decode comes first
            runs, sdk_runs = [], []
            for _ in range(args.runs):  # alternated, so that drifts in the machine's speed hit both
                runs.append(decode_rate(capture))
                sdk_runs.append(sdk_decode_rate(capture))
            frames, seconds, points = min(runs, key=lambda run: run[1])
            print(f"capture {label}: {size_mb:.0f} MB, {frames} sweeps")
            rate = points / seconds / 1e6
            ours = frames / seconds
            print(f"  dustdata decode+XYZ: {ours:8.0f} sweeps/s  ({rate:.1f} M points/s)")
            sdk_rates = [value for value in sdk_runs if isinstance(value, float)]
            if sdk_rates:
                sdk_rate = max(sdk_rates)
                print(f"  ouster-sdk 1.0.1   : {sdk_rate:8.0f} sweeps/s  (dustdata at {ours / sdk_rate:.2f}x)")
            else:
                print(f"  ouster-sdk: {sdk_runs[0]}")
            if mtu is None:
                writes = [write_rate(capture, tmp / f"store-{run}") for run in range(args.runs)]
                points_written, write_seconds = min(writes, key=lambda write: write[1])
                print(f"  store write: {points_written / write_seconds / 1e6:.1f} M points/s (best of {args.runs})")
            capture.unlink()
        short, long = tmp / "short.pcap", tmp / "long.pcap"
        build_capture(short, 50, 1500)
        build_capture(long, 500, 1500)
        rss_short = peak_rss_ingest(short, tmp / "s1")
        rss_long = peak_rss_ingest(long, tmp / "s2")
        ratio = rss_long / rss_short
        print(f"peak RSS ingest: 50 sweeps {rss_short:.0f} MiB, 500 sweeps {rss_long:.0f} MiB ({ratio:.2f}x)")


if __name__ == "__main__":
    main()
