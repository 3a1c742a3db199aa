"""Ouster PCAP source: a capture file plus its metadata JSON, yielding Frames.

Lidar packets are the UDP datagrams sent to the metadata's ``udp_port_lidar``;
when the metadata names no port, datagrams of exactly the lidar packet size
are taken. Everything else (IMU packets, foreign traffic) is ignored.
"""

from __future__ import annotations

import itertools
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dustdata.errors import CorruptPacketError, MetadataError
from dustdata.formats.ouster.metadata import SensorInfo, parse_metadata
from dustdata.formats.ouster.packets import PacketFormat
from dustdata.formats.ouster.sweeps import PacketGrouper, SweepStats
from dustdata.formats.pcap.read import iter_datagram_batches
from dustdata.formats.pcap.records import CaptureStats
from dustdata.sources.ouster_frames import frames_from_groups, sweeps_from_packets

if TYPE_CHECKING:
    from collections.abc import Iterator

    import numpy.typing as npt

    from dustdata.formats.pcap.windows import Payload
    from dustdata.frame import Frame


def default_metadata_path(capture: Path) -> Path:
    """The metadata JSON conventionally stored beside a capture."""
    return capture.with_suffix(".json")


@dataclass
class PacketCounts:
    """What a capture holds, gathered while selecting lidar packets."""

    lidar: int = 0
    wrong_size: int = 0
    other_ports: dict[int, int] = field(default_factory=dict)
    other_sizes: dict[int, int] = field(default_factory=dict)


class PcapSource:
    """An Ouster capture (pcap/pcapng) with the metadata of the sensor that made it."""

    def __init__(self, path: Path, *, meta: Path | None = None) -> None:
        """Open ``path``; ``meta`` defaults to the JSON file beside it."""
        self.path = Path(path)
        self.meta_path = Path(meta) if meta is not None else default_metadata_path(self.path)
        if not self.meta_path.exists():
            raise MetadataError(f"{self.meta_path}: metadata file not found (pass --meta)")
        self.info: SensorInfo = parse_metadata(self.meta_path)
        self.format = PacketFormat(self.info)
        self.capture_stats = CaptureStats()
        self.sweep_stats = SweepStats()
        self.counts = PacketCounts()
        self._size = self.path.stat().st_size if self.path.is_file() else 0

    def input_files(self) -> list[Path]:
        """The capture and its metadata."""
        return [self.path, self.meta_path]

    def progress_fraction(self) -> float | None:
        """Bytes of the capture read so far, as a share of its size."""
        size = self._size
        return min(self.capture_stats.bytes_read / size, 1.0) if size else None

    def lidar_packets(self) -> Iterator[Payload]:
        """Payload of every lidar packet, in capture order; the first is checked against the metadata.

        Capture timestamps are not kept: sweeps carry the sensor's own per-column times.
        """
        size = self.format.size
        for run, count in self.lidar_runs():
            if count == 1:
                yield run
            else:
                yield from (run[index * size : (index + 1) * size] for index in range(count))

    def lidar_runs(self) -> Iterator[tuple[Payload, int]]:
        """Lidar packets as runs: (packets back to back, how many), all of a run from one sweep.

        Packets are selected a batch of datagrams at a time, by port (or by
        size when the metadata names no port), and copied out of the capture
        together; a run is the packets of a batch that share a frame id, so a
        sweep is one or two runs and needs no further join.
        """
        self.capture_stats = CaptureStats()
        self.counts = PacketCounts()
        port = self.info.udp_port_lidar
        size = self.format.size
        frame_id_bytes = self.format.frame_id_bytes
        counts = self.counts
        for batch in iter_datagram_batches(self.path, self.capture_stats):
            right_size = batch.length == size
            if port is None:
                lidar = right_size
                _tally(counts.other_ports, batch.dst_port[~lidar])
                _tally(counts.other_sizes, batch.length[~lidar])
            else:
                on_port = batch.dst_port == port
                lidar = on_port & right_size
                _tally(counts.other_ports, batch.dst_port[~on_port])
                wrong_size = batch.length[on_port & ~right_size]
                counts.wrong_size += len(wrong_size)
                _tally(counts.other_sizes, wrong_size)
            indices = np.flatnonzero(lidar)
            if not len(indices):
                continue
            block = batch.block(indices)
            if block is None:
                payloads = batch.payloads(indices)
                if not counts.lidar:
                    self._check_identity(payloads[0])
                counts.lidar += len(payloads)
                yield from ((payload, 1) for payload in payloads)
                continue
            if not counts.lidar:
                self._check_identity(block[0].data)
            counts.lidar += len(block)
            frame_ids = block[:, frame_id_bytes].astype(np.uint32)
            frame_ids <<= (8 * np.arange(frame_ids.shape[1], dtype=np.uint32))[None, :]
            sweep_of = frame_ids.sum(axis=1, dtype=np.uint64)
            cuts = [0, *(np.flatnonzero(sweep_of[1:] != sweep_of[:-1]) + 1).tolist(), len(block)]
            flat = block.reshape(-1).data
            for start, stop in itertools.pairwise(cuts):
                yield flat[start * size : stop * size], stop - start
        self._check_counts()

    def _check_counts(self) -> None:
        counts = self.counts
        if counts.lidar:
            if counts.wrong_size:
                warnings.warn(
                    f"{self.path}: skipped {counts.wrong_size} packets of the wrong size for {self.info.profile.name}",
                    stacklevel=3,
                )
            return
        port = self.info.udp_port_lidar
        if counts.wrong_size or (port is None and counts.other_sizes):
            raise MetadataError(
                f"{self.path}: no lidar packet has the {self.format.size} bytes that {self.meta_path.name} "
                f"implies ({self.info.profile.name}, {self.info.pixels_per_column} beams): "
                f"metadata of another sensor or mode (sizes seen: {self._sizes_seen()})"
            )
        seen = ", ".join(f"{key} ({value})" for key, value in sorted(self.counts.other_ports.items())) or "none"
        where = f"on UDP port {port}" if port is not None else f"of {self.format.size} bytes"
        raise MetadataError(f"{self.path}: no lidar packets {where}; UDP ports seen: {seen}")

    def _sizes_seen(self) -> str:
        return ", ".join(f"{size} B x {count}" for size, count in sorted(self.counts.other_sizes.items()))

    def _check_identity(self, packet: Payload) -> None:
        header = self.format.packet_header(packet)
        expected_sn = self.info.prod_sn
        if header and expected_sn.isdigit() and header.get("prod_sn") not in (0, int(expected_sn)):
            raise MetadataError(
                f"{self.path}: packets come from sensor sn {header['prod_sn']}, "
                f"{self.meta_path.name} describes sn {expected_sn}: metadata of another sensor"
            )

    def frames(self, recording: str, *, keep_partial: bool = False) -> Iterator[Frame]:
        """The capture's sweeps as Frames (partial first/last sweeps dropped unless asked)."""
        self.sweep_stats = SweepStats()
        groups = PacketGrouper(self.info, self.sweep_stats).groups_of_runs(self.lidar_runs())
        with self._packet_errors_named():
            yield from frames_from_groups(
                self.info, groups, recording, keep_partial=keep_partial, stats=self.sweep_stats
            )

    @contextmanager
    def _packet_errors_named(self) -> Iterator[None]:
        """Prefix the capture's path to a corrupt packet's message (the decoder does not know the file)."""
        try:
            yield
        except CorruptPacketError as error:
            raise CorruptPacketError(f"{self.path}: {error}") from None

    def describe(self) -> str:
        """What ``dustdata info`` prints: sensor, profile, mode, sweeps, duration, packets."""
        stats = SweepStats()
        first_ns: int | None = None
        last_ns = 0
        with self._packet_errors_named():
            for sweep in sweeps_from_packets(self.info, self.lidar_packets(), keep_partial=True, stats=stats):
                times = sweep.timestamp[sweep.valid]
                if len(times):
                    first_ns = int(times.min()) if first_ns is None else min(first_ns, int(times.min()))
                    last_ns = max(last_ns, int(times.max()))
        duration_s = 0.0 if first_ns is None else (last_ns - first_ns) / 1e9
        info = self.info
        capture = self.capture_stats
        lines = [
            f"file:       {self.path}",
            f"metadata:   {self.meta_path}",
            f"sensor:     {info.prod_line} (sn {info.prod_sn})",
            f"firmware:   {info.firmware}",
            f"profile:    {info.profile.name}{' (dual return)' if info.profile.dual else ''}",
            (
                f"mode:       {info.lidar_mode} ({info.pixels_per_column} beams x {info.columns_per_frame} columns, "
                f"window {info.column_window[0]}-{info.column_window[1]})"
            ),
            f"sweeps:     {stats.sweeps} ({stats.incomplete} incomplete)",
            f"duration:   {duration_s:.3f} s",
            (
                f"packets:    {self.counts.lidar} lidar of {info.packet_size} bytes, "
                f"{sum(self.counts.other_ports.values())} other, {self.counts.wrong_size} of the wrong size"
            ),
            (
                f"dropped:    {stats.duplicates} duplicate, {stats.late} late packets; "
                f"{capture.incomplete_fragments} incomplete IP fragment sets"
            ),
        ]
        if capture.truncated:
            lines.append("warning:    capture ends inside a record (truncated)")
        return "\n".join(lines)


def _tally(counts: dict[int, int], values: npt.NDArray[np.int64]) -> None:
    """Add how often each value occurs to ``counts``."""
    if len(values):
        for value, times in zip(*np.unique(values, return_counts=True), strict=True):
            counts[int(value)] = counts.get(int(value), 0) + int(times)
