"""Ouster PCAP source: a capture file plus its metadata JSON, yielding Frames.

Lidar packets are the UDP datagrams of the lidar packet size sent to the
metadata's ``udp_port_lidar`` (any port when the metadata names none) whose
header carries the sensor's serial number. A capture of several sensors is
read with one metadata file per sensor and the serial of the one to read
(:mod:`dustdata.sources.ouster_sensors`); everything else (IMU packets, other
sensors, foreign traffic) is ignored, and other sensors are named.
"""

from __future__ import annotations

import itertools
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dustdata.errors import CorruptPacketError, MetadataError
from dustdata.formats.ouster.packets import PacketFormat
from dustdata.formats.ouster.sweeps import PacketGrouper, SweepStats
from dustdata.formats.pcap.read import iter_datagram_batches
from dustdata.formats.pcap.records import CaptureStats
from dustdata.sources.ouster_frames import frames_from_groups, sweeps_from_packets
from dustdata.sources.ouster_sensors import (
    PacketCounts,
    SensorMeta,
    SensorPackets,
    ambiguous_sensor,
    choose_sensor,
    default_metadata_path,
    load_sensors,
)

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence

    from dustdata.formats.ouster.metadata import SensorInfo
    from dustdata.formats.pcap.windows import Payload
    from dustdata.frame import Frame

__all__ = ["PacketCounts", "PcapSource", "default_metadata_path"]


class PcapSource:
    """An Ouster capture (pcap/pcapng) with the metadata of the sensor (or sensors) that made it."""

    def __init__(self, path: Path, *, meta: Path | Sequence[Path] | None = None, sensor: str | None = None) -> None:
        """Open ``path``; ``meta`` defaults to the JSON file beside it, ``sensor`` picks one of several by serial."""
        self.path = Path(path)
        self.sensors: list[SensorMeta] = load_sensors(self.path, meta)
        self.chosen: SensorMeta | None = choose_sensor(self.path, self.sensors, sensor)
        self.capture_stats = CaptureStats()
        self.sweep_stats = SweepStats()
        self.counts = PacketCounts()
        self._size = self.path.stat().st_size if self.path.is_file() else 0

    def _sensor(self) -> SensorMeta:
        if self.chosen is None:
            raise ambiguous_sensor(self.path, self.sensors)
        return self.chosen

    @property
    def info(self) -> SensorInfo:
        """The metadata of the sensor read."""
        return self._sensor().info

    @property
    def meta_path(self) -> Path:
        """The metadata file of the sensor read."""
        return self._sensor().path

    @property
    def format(self) -> PacketFormat:
        """The sensor's packet layout."""
        return PacketFormat(self.info)

    def input_files(self) -> list[Path]:
        """The capture and the metadata given."""
        return [self.path, *(sensor.path for sensor in self.sensors)]

    def progress_fraction(self) -> float | None:
        """Bytes of the capture read so far, as a share of its size."""
        size = self._size
        return min(self.capture_stats.bytes_read / size, 1.0) if size else None

    def lidar_packets(self) -> Iterator[Payload]:
        """Payload of every lidar packet of the sensor, in capture order.

        Capture timestamps are not kept: sweeps carry the sensor's own per-column times.
        """
        size = self.format.size
        for run, count in self.lidar_runs():
            if count == 1:
                yield run
            else:
                yield from (run[index * size : (index + 1) * size] for index in range(count))

    def lidar_runs(self) -> Iterator[tuple[Payload, int]]:
        """The sensor's lidar packets as runs: (packets back to back, how many), all of a run from one sweep.

        Warns, at the end, of packets of the wrong size and of other sensors' packets.
        """
        sensor = self._sensor()
        self.capture_stats = CaptureStats()
        selection = SensorPackets(sensor, PacketFormat(sensor.info).size)
        self.counts = selection.counts
        yield from self._runs(selection, self.capture_stats)
        self._check_counts(selection)

    def _runs(self, selection: SensorPackets, stats: CaptureStats) -> Iterator[tuple[Payload, int]]:
        """Packets are selected a batch of datagrams at a time and copied out of the capture together.

        A run is the packets of a batch that share a frame id, so a sweep is
        one or two runs and needs no further join.
        """
        size = selection.size
        frame_id_bytes = PacketFormat(selection.sensor.info).frame_id_bytes
        counts = selection.counts
        for batch in iter_datagram_batches(self.path, stats):
            indices = selection.select(batch)
            if not len(indices):
                continue
            block = batch.block(indices)
            if block is None:
                payloads = selection.claim(batch.payloads(indices))
                counts.lidar += len(payloads)
                yield from ((payload, 1) for payload in payloads)
                continue
            block = selection.claim_block(block)
            if not len(block):
                continue
            counts.lidar += len(block)
            frame_ids = block[:, frame_id_bytes].astype(np.uint32)
            frame_ids <<= (8 * np.arange(frame_ids.shape[1], dtype=np.uint32))[None, :]
            sweep_of = frame_ids.sum(axis=1, dtype=np.uint64)
            cuts = [0, *(np.flatnonzero(sweep_of[1:] != sweep_of[:-1]) + 1).tolist(), len(block)]
            flat = block.reshape(-1).data
            for start, stop in itertools.pairwise(cuts):
                yield flat[start * size : stop * size], stop - start

    def _check_counts(self, selection: SensorPackets) -> None:
        """Warn of skipped packets when some were the sensor's; say why when none were."""
        counts, sensor = selection.counts, selection.sensor
        info, port = sensor.info, sensor.info.udp_port_lidar
        if counts.lidar:
            unexplained = counts.wrong_size_unexplained(port)
            if unexplained:
                warnings.warn(
                    f"{self.path}: skipped {unexplained} packets of the wrong size for {info.profile.name}",
                    stacklevel=3,
                )
            others = counts.other_sensors(port)
            if others:
                warnings.warn(
                    f"{self.path}: the capture holds other sensors' lidar packets too ({'; '.join(others)}); "
                    f"read only those of {sensor.label}",
                    stacklevel=3,
                )
            return
        if counts.other_serials:
            found = max(counts.other_serials, key=lambda serial: counts.other_serials[serial])
            raise MetadataError(
                f"{self.path}: packets come from sensor sn {found}, "
                f"{sensor.path.name} describes sn {info.prod_sn}: metadata of another sensor"
            )
        if counts.wrong_size or (port is None and counts.other_sizes):
            raise MetadataError(
                f"{self.path}: no lidar packet has the {selection.size} bytes that {sensor.path.name} "
                f"implies ({info.profile.name}, {info.pixels_per_column} beams): "
                f"metadata of another sensor or mode (sizes seen: {_sizes_seen(counts)})"
            )
        seen = ", ".join(f"{key} ({value})" for key, value in sorted(counts.other_ports.items())) or "none"
        where = f"on UDP port {port}" if port is not None else f"of {selection.size} bytes"
        raise MetadataError(f"{self.path}: no lidar packets {where}; UDP ports seen: {seen}")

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
        """What ``dustdata info`` prints: each sensor (profile, mode, sweeps, duration, packets), then others seen."""
        described = self.sensors if self.chosen is None else [self.chosen]
        lines = [f"file:       {self.path}"]
        if len(self.sensors) > 1:
            lines.append(f"sensors:    {len(self.sensors)} ({', '.join(sensor.label for sensor in self.sensors)})")
        counts, port = PacketCounts(), None
        stats = CaptureStats()
        for number, sensor in enumerate(described, start=1):
            if len(described) > 1:
                lines.append(f"--- sensor {number} of {len(described)}")
            stats = CaptureStats()
            selection = SensorPackets(sensor, PacketFormat(sensor.info).size)
            lines += self._describe_sensor(selection, stats)
            counts, port = selection.counts, sensor.info.udp_port_lidar
        others = counts.other_sensors(port, self.sensors)
        if others:
            lines.append(f"others:     {'; '.join(others)} (no metadata given: pass it with --meta)")
        if stats.truncated:
            lines.append("warning:    capture ends inside a record (truncated)")
        return "\n".join(lines)

    def _describe_sensor(self, selection: SensorPackets, capture: CaptureStats) -> list[str]:
        """The lines of one sensor: what its metadata says and what its packets hold."""
        info, meta = selection.sensor.info, selection.sensor.path
        stats = SweepStats()
        first_ns: int | None = None
        last_ns = 0
        size = selection.size
        packets = (
            run[index * size : (index + 1) * size]
            for run, count in self._runs(selection, capture)
            for index in range(count)
        )
        with self._packet_errors_named():
            for sweep in sweeps_from_packets(info, packets, keep_partial=True, stats=stats):
                times = sweep.timestamp[sweep.valid]
                if len(times):
                    first_ns = int(times.min()) if first_ns is None else min(first_ns, int(times.min()))
                    last_ns = max(last_ns, int(times.max()))
        duration_s = 0.0 if first_ns is None else (last_ns - first_ns) / 1e9
        counts = selection.counts
        port = info.udp_port_lidar
        lines = [
            f"metadata:   {meta}",
            f"sensor:     {info.prod_line} (sn {info.prod_sn})",
            f"firmware:   {info.firmware}",
            f"profile:    {info.profile.name}{' (dual return)' if info.profile.dual else ''}",
            (
                f"mode:       {info.lidar_mode} ({info.pixels_per_column} beams x {info.columns_per_frame} columns, "
                f"window {info.column_window[0]}-{info.column_window[1]})"
            ),
        ]
        if info.assumed:
            lines.append(f"assumed:    {'; '.join(info.assumed)} (not in the metadata)")
        where = f"on UDP port {port}" if port is not None else "(any port: the metadata names none)"
        lines += [
            f"sweeps:     {stats.sweeps} ({stats.incomplete} incomplete)",
            f"duration:   {duration_s:.3f} s",
            (
                f"packets:    {counts.lidar} lidar of {info.packet_size} bytes {where}, "
                f"{sum(counts.other_ports.values())} other, {counts.wrong_size} of the wrong size"
            ),
            (
                f"dropped:    {stats.duplicates} duplicate, {stats.late} late packets; "
                f"{capture.incomplete_fragments} incomplete IP fragment sets"
            ),
        ]
        return lines


def _sizes_seen(counts: PacketCounts) -> str:
    return ", ".join(f"{size} B x {count}" for size, count in sorted(counts.other_sizes.items()))
