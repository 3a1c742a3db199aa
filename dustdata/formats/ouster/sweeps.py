"""Ouster sweeps: lidar packets grouped by frame id and assembled into staggered sweeps.

A sweep's packets are only peeked at (their frame id) while they stream in,
and decoded together once the sweep is closed. A sweep stays in the sensor's
staggered layout (column = measurement id); :mod:`dustdata.formats.ouster.points`
has the geometry that turns it into an image or points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import CorruptPacketError, PacketError
from dustdata.formats.ouster.packets import PacketFormat, gather_field
from dustdata.formats.ouster.profiles import FRAME_ID_MODULUS

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo
    from dustdata.formats.ouster.packets import HeaderField, Packet
    from dustdata.formats.ouster.profiles import Profile


@dataclass(frozen=True)
class PixelLayout:
    """Where a sweep buffer keeps each column and each pixel, in bytes.

    ``packets`` is a sweep's packets back to back as they arrived; when every
    column came once and in order (nearly always) it is decoded in place.
    ``columns`` holds one column record per measurement id, zeros where none
    arrived; any other sweep is scattered into it. Pixels are numbered in
    arrival order, ``measurement id * beams + beam``.
    """

    name: str
    column_offset: npt.NDArray[np.intp]  # (W,) where each column's header starts
    pixel_offset: npt.NDArray[np.intp]  # (W * H,) where each pixel starts
    grid: tuple[tuple[int, ...], tuple[int, ...], int]  # the pixels' 32-bit words as a view: shape, strides, offset

    @classmethod
    def of(cls, info: SensorInfo, name: str) -> PixelLayout:
        """The ``packets`` or ``columns`` layout of a sensor's sweeps."""
        packet_format = PacketFormat(info)
        profile = info.profile
        width, height, column_bytes = info.columns_per_frame, info.pixels_per_column, packet_format.column_bytes
        pixel = ((height, profile.pixel_bytes // 4), (profile.pixel_bytes, 4))
        grid: tuple[tuple[int, ...], tuple[int, ...], int]
        if name == "packets":
            packets = -(-width // info.columns_per_packet)
            column_offset = packet_format.column_offsets(packets)[:width]
            grid = (
                (packets, info.columns_per_packet, *pixel[0]),
                (packet_format.size, column_bytes, *pixel[1]),
                profile.packet_header_bytes() + profile.column_header_bytes(),
            )
        else:
            column_offset = np.arange(width, dtype=np.intp) * column_bytes
            grid = ((width, *pixel[0]), (column_bytes, *pixel[1]), profile.column_header_bytes())
        beam_offset = profile.column_header_bytes() + np.arange(height) * profile.pixel_bytes
        pixel_offset = (column_offset[:, None] + beam_offset[None, :]).reshape(-1)
        return cls(name=name, column_offset=column_offset, pixel_offset=pixel_offset.astype(np.intp), grid=grid)

    def pixel_words(self, data: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint32]:
        """A sweep's pixels as the rows of one array, (W * H, 32-bit words per pixel), in arrival order: one copy."""
        shape, strides, offset = self.grid
        words = np.ndarray(shape, dtype="<u4", buffer=data, offset=offset, strides=strides)
        width = len(self.column_offset)
        return np.ascontiguousarray(words).reshape(-1, shape[-1])[: width * shape[-2]]


@dataclass
class RawSweep:
    """One sweep in the sensor's staggered layout: its bytes, decoded on demand.

    :attr:`columns` gives each pixel field as it arrives, (W, H): measurement
    id by beam; :meth:`image` the vendor's (H, W) staggered image.
    """

    frame_id: int
    timestamp: npt.NDArray[np.uint64]  # (W,)
    measurement_id: npt.NDArray[np.uint16]  # (W,)
    status: npt.NDArray[np.uint32]  # (W,)
    received: npt.NDArray[np.bool_]  # (W,) a packet carried this column
    data: npt.NDArray[np.uint8]  # the sweep's bytes, laid out as ``layout`` says
    layout: PixelLayout
    profile: Profile
    packets: int
    duplicates: int
    complete: bool

    @property
    def field_names(self) -> tuple[str, ...]:
        """Decodable pixel fields (raw words and flags left out)."""
        return tuple(name for name in self.profile.field_names if not name.startswith(("RAW32", "FLAGS")))

    def field(self, name: str) -> npt.NDArray[Any]:
        """One pixel field, (W, H) in arrival order; zeros where no packet came."""
        pixel_field = self.profile.field(name)
        if pixel_field is None:
            msg = f"profile {self.profile.name} has no field {name}"
            raise KeyError(msg)
        return gather_field(self.data, self.layout.pixel_offset, pixel_field).reshape(len(self.timestamp), -1)

    @property
    def columns(self) -> dict[str, npt.NDArray[Any]]:
        """Every decodable field, (W, H) each."""
        return {name: self.field(name) for name in self.field_names}

    def image(self, name: str) -> npt.NDArray[Any]:
        """The (H, W) staggered image of a field, as the vendor lays it out."""
        return np.ascontiguousarray(self.field(name).T)

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        """Columns that arrived and whose status marks them valid."""
        valid: npt.NDArray[np.bool_] = self.received & ((self.status & 1) == 1)
        return valid


@dataclass
class SweepStats:
    """Counts gathered while batching packets into sweeps."""

    packets: int = 0
    wrong_size: int = 0
    duplicates: int = 0
    late: int = 0
    sweeps: int = 0
    incomplete: int = 0
    dropped_partial: int = 0


class PacketGrouper:
    """Groups lidar packets into sweeps by frame id (cheap: packets are only peeked at).

    Handles 16/32-bit frame-id wrap-around, packets out of order across one
    sweep boundary and late packets of sweeps already closed (counted, dropped).
    """

    def __init__(self, info: SensorInfo, stats: SweepStats) -> None:
        """Prepare grouping for ``info``'s packets."""
        packet_format = PacketFormat(info)
        self.stats = stats
        self._size = packet_format.size
        self._frame_id_bytes = packet_format.frame_id_bytes
        self._modulus = FRAME_ID_MODULUS[info.header_type]  # type: ignore[index]
        self._open: dict[int, list[Packet]] = {}
        self._newest: int | None = None
        self._closed_below: int | None = None

    def _unwrap(self, frame_id: int) -> int:
        if self._newest is None:
            return frame_id
        half = self._modulus // 2
        delta = (frame_id - self._newest + half) % self._modulus - half
        return self._newest + delta

    def push(self, packet: Packet) -> Iterator[tuple[int, list[Packet]]]:
        """Add one packet; yield (frame id, packets) of sweeps that can no longer grow."""
        if len(packet) != self._size:
            self.stats.wrong_size += 1
            return
        yield from self.push_run(packet, 1)

    def push_run(self, run: Packet, count: int) -> Iterator[tuple[int, list[Packet]]]:
        """Add ``count`` packets of one sweep, back to back in ``run``; as :meth:`push` for each.

        A sweep's packet list then holds such runs; the assembler joins them.
        """
        self.stats.packets += count
        sequence = self._unwrap(int.from_bytes(run[self._frame_id_bytes], "little"))
        if self._closed_below is not None and sequence < self._closed_below:
            self.stats.late += count
            return
        self._open.setdefault(sequence, []).append(run)
        if self._newest is None or sequence > self._newest:
            self._newest = sequence
            # Keep the previous sweep open for stragglers; close anything older.
            for closed in sorted(key for key in self._open if key < sequence - 1):
                yield self._close(closed)

    def finish(self) -> Iterator[tuple[int, list[Packet]]]:
        """Close every open sweep (end of stream)."""
        for closed in sorted(self._open):
            yield self._close(closed)

    def _close(self, sequence: int) -> tuple[int, list[Packet]]:
        self._closed_below = sequence + 1
        return sequence % self._modulus, self._open.pop(sequence)

    def groups(self, packets: Iterable[Packet]) -> Iterator[tuple[int, list[Packet]]]:
        """All sweeps' packet groups of a stream, in order.

        :meth:`push` inlined for the common case, a packet of the newest
        sweep: a generator per packet would cost more than the rest.
        """
        size, frame_id_bytes, stats = self._size, self._frame_id_bytes, self.stats
        current: list[Packet] | None = None
        current_id = -1
        from_bytes = int.from_bytes
        for packet in packets:
            if (
                current is not None
                and len(packet) == size
                and from_bytes(packet[frame_id_bytes], "little") == current_id
            ):
                stats.packets += 1
                current.append(packet)
                continue
            yield from self.push(packet)
            newest = self._newest
            current = self._open.get(newest) if newest is not None else None
            current_id = newest % self._modulus if newest is not None else -1
        yield from self.finish()

    def groups_of_runs(self, runs: Iterable[tuple[Packet, int]]) -> Iterator[tuple[int, list[Packet]]]:
        """All sweeps' packet groups of a stream of runs: (packets of one sweep back to back, how many)."""
        for run, count in runs:
            yield from self.push_run(run, count)
        yield from self.finish()


class SweepAssembler:
    """Decodes packet groups into staggered sweeps and applies the partial-sweep policy.

    Duplicates (the first copy wins) and dropped packets (their columns stay
    not received and carry no returns) are handled here; the first and last
    sweeps of a stream are dropped when partial unless ``keep_partial``.
    """

    def __init__(self, info: SensorInfo, *, keep_partial: bool = False, stats: SweepStats | None = None) -> None:
        """Prepare decoding for ``info``'s packets."""
        self.info = info
        self.format = PacketFormat(info)
        self.keep_partial = keep_partial
        self.stats = stats if stats is not None else SweepStats()
        self._packets_layout = PixelLayout.of(info, "packets")
        self._columns_layout = PixelLayout.of(info, "columns")
        self._in_order = np.arange(info.columns_per_frame, dtype=np.intp)
        self._window_columns = info.window_columns  # computed by the metadata on every call
        # where the column headers read lie, by packet count (nearly always one)
        self._headers: dict[int, tuple[HeaderField, HeaderField, HeaderField]] = {}

    def sweeps(self, groups: Iterable[tuple[int, list[Packet]]]) -> Iterator[RawSweep]:
        """Sweeps of a stream of packet groups; the newest is held back until the next arrives."""
        held: RawSweep | None = None
        first = True
        for frame_id, packets in groups:
            sweep = self._assemble(frame_id, packets)
            if held is not None:
                if not (first and not held.complete and not self.keep_partial):
                    yield self._count(held)
                else:
                    self.stats.dropped_partial += 1
                first = False
            held = sweep
        if held is not None:
            if held.complete or self.keep_partial:
                yield self._count(held)
            else:
                self.stats.dropped_partial += 1

    def _count(self, sweep: RawSweep) -> RawSweep:
        self.stats.sweeps += 1
        self.stats.incomplete += int(not sweep.complete)
        return sweep

    def _measurement_error(self, frame_id: int, measurement: npt.NDArray[np.intp]) -> PacketError:
        """Blame the metadata when the packets are consistent (ids run on, past the mode), else the packet.

        The caller (who knows the capture file) prefixes its path to a corrupt packet's message.
        """
        info, width = self.info, self.info.columns_per_frame
        per_packet = measurement.reshape(-1, info.columns_per_packet)
        bad = np.flatnonzero((per_packet >= width).any(axis=1))
        if (np.diff(per_packet[bad], axis=1) == 1).all():
            return PacketError(
                f"{info.origin}: measurement id {int(measurement.max())} >= columns_per_frame {width}: "
                "metadata of another sensor or mode"
            )
        packet = int(bad[0])
        return CorruptPacketError(
            f"corrupt lidar packet {packet} of the sweep with frame id {frame_id}: its column measurement ids "
            f"are not consecutive and reach {int(per_packet[packet].max())} (columns_per_frame {width})"
        )

    def _assemble(self, frame_id: int, packets: list[Packet]) -> RawSweep:
        info = self.info
        width = info.columns_per_frame
        # One run of packets (all of a sweep, copied together by the reader) needs no join.
        data = np.frombuffer(packets[0] if len(packets) == 1 else b"".join(packets), dtype=np.uint8)
        count = len(data) // self.format.size
        headers = self._headers.get(count)
        if headers is None:
            arrival = self.format.column_offsets(count)
            field_of = self.format.header_field
            fields = field_of(arrival, "MEASUREMENT_ID"), field_of(arrival, "TIMESTAMP"), field_of(arrival, "STATUS")
            headers = self._headers.setdefault(count, fields)
        measurement = headers[0].read(data).astype(np.intp)
        if len(measurement) and int(measurement.max()) >= width:
            raise self._measurement_error(frame_id, measurement)
        timestamp, status = headers[1].read(data), headers[2].read(data)
        if len(measurement) == width and np.array_equal(measurement, self._in_order):
            # The common case: every column once, in order. Decoded in place.
            layout, duplicates = self._packets_layout, 0
            received = np.ones(width, dtype=bool)
        else:
            layout = self._columns_layout
            _, first_index = np.unique(measurement, return_index=True)
            duplicates = len(measurement) - len(first_index)
            present = measurement[first_index]
            column_bytes = self.format.column_bytes
            columns = np.zeros((width, column_bytes), dtype=np.uint8)
            arrived = np.ndarray(
                (count, info.columns_per_packet, column_bytes),
                dtype=np.uint8,
                buffer=data,
                offset=info.profile.packet_header_bytes(),
                strides=(self.format.size, column_bytes, 1),
            )
            columns[present] = arrived[np.divmod(first_index, info.columns_per_packet)]
            data = columns.reshape(-1)
            received = np.zeros(width, dtype=bool)
            received[present] = True
            scattered_time = np.zeros(width, dtype=np.uint64)
            scattered_time[present] = timestamp[first_index]
            scattered_status = np.zeros(width, dtype=np.uint32)
            scattered_status[present] = status[first_index]
            timestamp, status = scattered_time, scattered_status
        self.stats.duplicates += duplicates
        return RawSweep(
            frame_id=frame_id,
            timestamp=timestamp,
            measurement_id=np.arange(width, dtype=np.uint16),
            status=status.astype(np.uint32, copy=False),
            received=received,
            data=data,
            layout=layout,
            profile=info.profile,
            packets=count,
            duplicates=duplicates,
            complete=layout is self._packets_layout or bool(received[self._window_columns].all()),
        )
