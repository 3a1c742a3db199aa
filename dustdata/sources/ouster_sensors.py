"""Which of a capture's datagrams are one sensor's lidar packets: its port, its packet size, its serial.

A capture may hold several sensors, on ports of their own or sharing one.
One metadata file describes one sensor: a source is given one per sensor
and told which to read. Packets with a header (every profile but LEGACY)
carry the sensor's serial number, and a sensor's packets are told from
another's on a shared port by it, as ouster-sdk does (a serial of 0 is
anyone's). LEGACY packets carry none: two LEGACY sensors of one geometry on
one port cannot be told apart. Datagrams no sensor claims are counted, and
those that look like lidar packets (a lidar packet's size, a lidar packet
header) are reported as another sensor's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dustdata.errors import MetadataError
from dustdata.formats.ouster.metadata import SensorInfo, parse_metadata
from dustdata.formats.ouster.profiles import header_bytes, lidar_packet_sizes

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from dustdata.formats.pcap.windows import DatagramBatch, Payload

#: Sizes lidar packets have, whatever their sensor (for telling them from IMU packets and other traffic).
LIDAR_SIZES = np.array(sorted(lidar_packet_sizes()), dtype=np.int64)
#: Where a standard packet header keeps the packet type and the serial number.
_STANDARD_TYPE = b"\x01\x00"
_STANDARD_SERIAL = header_bytes("standard", "prod_sn")


def default_metadata_path(capture: Path) -> Path:
    """The metadata JSON conventionally stored beside a capture."""
    return capture.with_suffix(".json")


@dataclass(frozen=True)
class SensorMeta:
    """One sensor as its metadata file describes it."""

    path: Path
    info: SensorInfo

    @property
    def serial(self) -> int | None:
        """The serial number its packets carry; None when the metadata names none."""
        prod_sn = self.info.prod_sn
        return int(prod_sn) if prod_sn.isdigit() and int(prod_sn) else None

    @property
    def label(self) -> str:
        """``sn 992137000142 (front.json)``."""
        return f"sn {self.info.prod_sn or '?'} ({self.path.name})"


def load_sensors(capture: Path, meta: Path | Sequence[Path] | None) -> list[SensorMeta]:
    """The sensors of the metadata files given (by default the JSON beside the capture), one per file.

    Raises:
        MetadataError: a file is missing or malformed, or two describe the same sensor.
    """
    paths = [meta] if isinstance(meta, Path | str) else list(meta or ())
    paths = [Path(path) for path in paths] or [default_metadata_path(capture)]
    sensors: list[SensorMeta] = []
    for path in paths:
        if not path.exists():
            raise MetadataError(f"{path}: metadata file not found (pass --meta)")
        sensor = SensorMeta(path, parse_metadata(path))
        for other in sensors:
            if sensor.serial is not None and sensor.serial == other.serial:
                raise MetadataError(
                    f"{capture}: {other.path.name} and {path.name} both describe sensor sn {sensor.info.prod_sn}"
                )
        sensors.append(sensor)
    return sensors


def choose_sensor(capture: Path, sensors: Sequence[SensorMeta], serial: str | None) -> SensorMeta | None:
    """The sensor whose serial is ``serial``; without one, the only sensor (None when several were given).

    Raises:
        MetadataError: no metadata describes sensor ``serial``.
    """
    if serial is None:
        return sensors[0] if len(sensors) == 1 else None
    for sensor in sensors:
        if sensor.info.prod_sn == serial.strip():
            return sensor
    given = ", ".join(sensor.label for sensor in sensors)
    raise MetadataError(f"{capture}: no metadata given describes sensor sn {serial} ({given}); pass it with --meta")


def ambiguous_sensor(capture: Path, sensors: Sequence[SensorMeta]) -> MetadataError:
    """The error of reading one sensor's frames when several sensors' metadata was given."""
    given = ", ".join(sensor.label for sensor in sensors)
    return MetadataError(
        f"{capture}: metadata of {len(sensors)} sensors given ({given}): "
        'choose one with --sensor SN (config: sensor = "SN")'
    )


@dataclass
class PacketCounts:
    """What a capture holds, gathered while selecting one sensor's lidar packets."""

    lidar: int = 0
    wrong_size: int = 0
    other_ports: dict[int, int] = field(default_factory=dict)
    other_sizes: dict[int, int] = field(default_factory=dict)
    #: Packets of the right port and size with another serial: another sensor's, on a shared port.
    other_serials: dict[int, int] = field(default_factory=dict)
    #: Lidar-looking datagrams of another port or size: (port, size, serial or 0 when unknown) -> packets.
    foreign: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def other_sensors(self, port: int | None, given: Sequence[SensorMeta] = ()) -> list[str]:
        """Lidar packets of sensors other than those ``given``, a phrase each (``sn 12 on port 7502: 64 packets``)."""
        skip_serials = {sensor.serial for sensor in given if sensor.serial is not None}
        skip_streams = {(sensor.info.udp_port_lidar, sensor.info.packet_size) for sensor in given}
        phrases = [
            f"sn {serial}{'' if port is None else f' on port {port}'}: {count} packets"
            for serial, count in sorted(self.other_serials.items())
            if serial not in skip_serials
        ]
        for (other_port, size, serial), count in sorted(self.foreign.items()):
            if serial in skip_serials or (not serial and {(other_port, size), (None, size)} & skip_streams):
                continue
            who = f"sn {serial}" if serial else "a sensor (no serial)"
            phrases.append(f"{who} on port {other_port}: {count} packets of {size} bytes")
        return phrases

    def wrong_size_unexplained(self, port: int | None) -> int:
        """Packets of the wrong size on the sensor's port that are no other sensor's lidar packets."""
        explained = sum(count for (other_port, _, _), count in self.foreign.items() if other_port == port)
        return max(self.wrong_size - explained, 0)


@dataclass
class SensorPackets:
    """Selects one sensor's lidar packets from batches of datagrams, and counts everything else."""

    sensor: SensorMeta
    size: int
    counts: PacketCounts = field(default_factory=PacketCounts)

    def select(self, batch: DatagramBatch) -> npt.NDArray[np.intp]:
        """The datagrams of the sensor's port (or any, when it names none) and packet size, in order."""
        counts = self.counts
        port = self.sensor.info.udp_port_lidar
        right_size = batch.length == self.size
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
        self._census(batch, ~lidar)
        return np.flatnonzero(lidar)

    def claim_block(self, block: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        """The rows of a block of selected packets whose serial is the sensor's (or unknown)."""
        serial = self.sensor.serial
        if serial is None or self.sensor.info.profile.header == "legacy":
            return block
        where = header_bytes(self.sensor.info.profile.header, "prod_sn")
        serials = _little_endian(block[:, where])
        mine = (serials == serial) | (serials == 0)
        if mine.all():
            return block
        _tally(self.counts.other_serials, serials[~mine].astype(np.int64))
        kept: npt.NDArray[np.uint8] = block[mine]
        return kept

    def claim(self, payloads: list[Payload]) -> list[Payload]:
        """The selected packets whose serial is the sensor's (or unknown), one by one."""
        serial = self.sensor.serial
        if serial is None or self.sensor.info.profile.header == "legacy":
            return payloads
        where = header_bytes(self.sensor.info.profile.header, "prod_sn")
        mine: list[Payload] = []
        for payload in payloads:
            found = int.from_bytes(payload[where], "little")
            if found in (0, serial):
                mine.append(payload)
            else:
                self.counts.other_serials[found] = self.counts.other_serials.get(found, 0) + 1
        return mine

    def _census(self, batch: DatagramBatch, unclaimed: npt.NDArray[np.bool_]) -> None:
        """Count the datagrams of lidar packet sizes the sensor does not claim, by port, size and serial.

        Only captures of several sensors have any: their headers are read one by one.
        """
        others = np.flatnonzero(unclaimed)  # few, nearly always: IMU packets
        if not len(others):
            return
        lidar_like = others[np.isin(batch.length[others], LIDAR_SIZES)]
        if not len(lidar_like):
            return
        ports, sizes = batch.dst_port[lidar_like].tolist(), batch.length[lidar_like].tolist()
        foreign = self.counts.foreign
        for port, size, payload in zip(ports, sizes, batch.payloads(lidar_like), strict=True):
            standard = bytes(payload[:2]) == _STANDARD_TYPE
            key = (port, size, int.from_bytes(payload[_STANDARD_SERIAL], "little") if standard else 0)
            foreign[key] = foreign.get(key, 0) + 1


def _little_endian(columns: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint64]:
    """Rows of little-endian bytes as integers."""
    weights = np.uint64(1) << (np.uint64(8) * np.arange(columns.shape[1], dtype=np.uint64))
    return np.asarray((columns.astype(np.uint64) * weights).sum(axis=1, dtype=np.uint64), dtype=np.uint64)


def _tally(counts: dict[int, int], values: npt.NDArray[np.int64] | npt.NDArray[np.uint64]) -> None:
    """Add how often each value occurs to ``counts``."""
    if len(values):
        for value, times in zip(*np.unique(values, return_counts=True), strict=True):
            counts[int(value)] = counts.get(int(value), 0) + int(times)
