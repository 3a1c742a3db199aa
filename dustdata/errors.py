"""Exception types of dustdata.

Every error a user can cause by handing us bad input derives from
:class:`DustdataError`; the CLI turns it into one line and exit code 2.
"""

from __future__ import annotations


class DustdataError(Exception):
    """Base class of all errors caused by bad input or configuration."""


class CaptureError(DustdataError):
    """A capture file (pcap, pcapng) cannot be read."""


class MetadataError(DustdataError):
    """Sensor metadata is malformed or does not match the data."""


class PacketError(DustdataError):
    """A lidar packet cannot be decoded."""


class CorruptPacketError(PacketError):
    """A lidar packet contradicts itself (its bytes, not the metadata, are wrong)."""


class StoreError(DustdataError):
    """A dataset store cannot be read or written."""


class BagError(DustdataError):
    """A ROS bag cannot be read or lacks what is needed."""


class OdometryError(DustdataError):
    """Odometry is missing, too short, or on an incompatible clock."""


class ConfigError(DustdataError):
    """A dataset config file is invalid."""


class BuildError(DustdataError):
    """A dataset build cannot start or a recording cannot be built."""


class OutputError(DustdataError):
    """An output folder cannot be used: not ours, not a folder, not writable."""


class InvalidNameError(DustdataError):
    """A name that becomes part of a path (recording, subset, dataset) is not safe."""


class SplitError(DustdataError):
    """Split manifests cannot be made or read, or they leak frames between splits."""
