"""Throughput of the capture reader on a large IPv4-fragmented Ouster capture.

Builds ~100 MB (``--megabytes``) from the OS0-32 sample's datagrams in a temp
dir, written at MTU 1500 (6 fragments per lidar packet) and as jumbo frames,
then prints records/s, MB/s and sweep-equivalents/s (64 lidar datagrams each)
for ``iter_datagrams``, the bare container walk, and dpkt's reader for
comparison, as the best CPU time of ``--runs``. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import dpkt
import psutil

from dustdata.formats.pcap.read import iter_capture_records, iter_datagrams
from dustdata.formats.pcap.records import CaptureStats, Datagram
from dustdata.formats.pcap.write import write_capture

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "ouster" / "OS-0-32-U1_v2.2.0_1024x10.pcap"
LIDAR_PORT = 7502
PACKETS_PER_SWEEP = 64


def repeated(datagrams: list[Datagram], target_bytes: int) -> list[Datagram]:
    """The sample's datagrams repeated, 0.1 s apart per copy, to about ``target_bytes`` of payload."""
    per_copy = sum(len(d.payload) for d in datagrams)
    copies = max(1, target_bytes // per_copy)
    start = datagrams[0].timestamp_ns
    return [
        d._replace(timestamp_ns=d.timestamp_ns + copy * 100_000_000 - start + 1_700_000_000_000_000_000)
        for copy in range(copies)
        for d in datagrams
    ]


def best_of(runs: int, action: object) -> float:
    assert callable(action)
    timings = []
    for _ in range(runs):
        began = time.process_time()  # CPU time: steadier than wall time on a shared machine
        action()
        timings.append(time.process_time() - began)
    return min(timings)


def report(label: str, seconds: float, records: int, size: int, lidar: int) -> None:
    print(
        f"{label:<44} {seconds * 1000:8.1f} ms  {records / seconds / 1e6:6.3f} M records/s  "
        f"{size / seconds / 1e6:7.1f} MB/s  {lidar / PACKETS_PER_SWEEP / seconds:7.0f} sweeps/s  "
        f"{seconds / records * 1e6:5.2f} us/record"
    )


def measure(path: Path, runs: int) -> None:
    size = path.stat().st_size
    stats = CaptureStats()
    lidar = sum(1 for d in iter_datagrams(path, stats) if d.dst_port == LIDAR_PORT)
    print(f"\n{path.name}: {size / 1e6:.0f} MB, {stats.records} records, {stats.udp_datagrams} datagrams")

    def drain_datagrams() -> None:
        for _ in iter_datagrams(path):
            pass

    def drain_records() -> None:
        for _ in iter_capture_records(path):
            pass

    def drain_dpkt() -> None:
        with path.open("rb") as file:
            reader = dpkt.pcapng.Reader(file) if path.suffix == ".pcapng" else dpkt.pcap.Reader(file)
            for _ in reader:
                pass

    report("iter_datagrams (link+IP+UDP+reassembly)", best_of(runs, drain_datagrams), stats.records, size, lidar)
    report("iter_capture_records (container walk)", best_of(runs, drain_records), stats.records, size, lidar)
    report("dpkt Reader (container walk)", best_of(runs, drain_dpkt), stats.records, size, lidar)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--megabytes", type=int, default=100)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    sample = list(iter_datagrams(SAMPLE))
    datagrams = repeated(sample, args.megabytes * 1_000_000)
    process = psutil.Process()
    with tempfile.TemporaryDirectory() as tmp:
        for name, fmt, mtu in (
            ("fragmented.pcap", "pcap", 1500),
            ("jumbo.pcap", "pcap", None),
            ("fragmented.pcapng", "pcapng", 1500),
        ):
            path = Path(tmp) / name
            began = time.perf_counter()
            write_capture(path, datagrams, fmt=fmt, mtu=mtu)  # type: ignore[arg-type]
            written = time.perf_counter() - began
            print(f"\nwrote {name} in {written:.2f} s ({path.stat().st_size / written / 1e6:.0f} MB/s)")
            rss_before = process.memory_info().rss
            measure(path, args.runs)
            print(f"RSS change while reading: {(process.memory_info().rss - rss_before) / 1e6:+.1f} MB")
            path.unlink()


if __name__ == "__main__":
    main()
