"""Write Ouster captures with the vendor's own packet writer, decode them back with the vendor's reader.

Runs under the separate interpreter that has ``ouster-sdk`` (never imported by
dustdata): ``python ouster_sdk_captures.py PLAN.json``. The plan lists
captures (each of one or more sensors, given by metadata files the tests
wrote) and metadata files whose SensorInfo to report. For each capture it
fills the vendor's LidarFrame with random values of every field the
profile's packets carry, encodes it with ``frame_to_packets``, records the
packets with the vendor's pcap writer (sensors interleaved packet by
packet), then reads the capture with ``PcapPacketSource`` and
``FrameBatcher`` and saves every field of every sweep as the vendor decodes
it (staggered), plus its XYZ (destaggered), in ``<capture>.npz``. The
SensorInfo reports go to the plan's ``infos_out`` JSON.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import ouster.sdk._bindings.pcap as vendor_pcap
from ouster.sdk import core, pcap
from ouster.sdk._bindings.client import FrameBatcher

WIDE = {"RANGE": np.uint32, "RANGE2": np.uint32}
NARROW = ("REFLECTIVITY", "REFLECTIVITY2", "FLAGS", "FLAGS2", "WINDOW")


def field_types(packet_format: Any) -> list[Any]:
    """Every field of the profile's packets (the raw words and the combined RGB left out), with its dtype."""
    types = []
    for name in sorted(packet_format.fields):
        if name.startswith("RAW32") or name == "RGB":
            continue
        dtype = WIDE.get(name, np.uint8 if name in NARROW else np.uint16)
        types.append(core.FieldType(name, np.dtype(dtype)))
    return types


def sweep_packets(info: Any, spec: dict[str, Any], frame_index: int, frame_id: int) -> list[Any]:
    """One sweep of random field values (a fifth of the ranges zero), encoded by the vendor."""
    packet_format = core.PacketFormat(info)
    frame = core.LidarFrame(info, field_types(packet_format))
    rng = np.random.default_rng([spec["seed"], frame_index])
    for name in frame.fields:
        values = frame.field(name)
        mask = packet_format.field_value_mask(name)
        values[:] = (rng.integers(0, 1 << 32, values.shape, dtype=np.uint64) & mask).astype(values.dtype)
        if name.startswith("RANGE"):
            values[rng.random(values.shape) < 0.2] = 0
    width = frame.w
    frame.frame_id = frame_id
    frame.measurement_id[:] = np.arange(width)
    frame.timestamp[:] = 1_700_000_000_000_000_000 + frame_id * 100_000_000 + np.arange(width) * 97_000
    frame.status[:] = 1
    for index, first, last in spec.get("invalid", []):
        if index == frame_index:
            frame.status[first : last + 1] = 0
    return core.frame_to_packets(frame, packet_format, spec["init_id"], spec["serial"])


def write_capture(capture: dict[str, Any]) -> None:
    """Record every sensor's sweeps, the sensors' packets interleaved one by one."""
    streams = []
    for spec in capture["sensors"]:
        info = core.SensorInfo(Path(spec["meta"]).read_text())
        packets = [
            packet
            for index, frame_id in enumerate(spec["frame_ids"])
            for packet in sweep_packets(info, spec, index, frame_id)
        ]
        streams.append((spec, packets))
    handle = vendor_pcap.record_initialize(capture["path"], 1500, False)
    try:
        seconds = 1_700_000_000.0
        for position in range(max(len(packets) for _, packets in streams)):
            for spec, packets in streams:
                if position < len(packets):
                    buffer = np.asarray(packets[position].buf)
                    port = spec["port"]
                    vendor_pcap.record_packet(handle, spec["src_ip"], "169.254.0.1", port, port, buffer, seconds)
                    seconds += 0.0001
    finally:
        vendor_pcap.record_uninitialize(handle)


def read_capture(capture: dict[str, Any]) -> dict[str, Any]:
    """Every sweep of every sensor the capture is read with, as the vendor decodes it."""
    source = pcap.PcapPacketSource(capture["path"], meta=capture["read"])
    infos = source.sensor_info
    types = [field_types(core.PacketFormat(info)) for info in infos]
    batchers = [FrameBatcher(info) for info in infos]
    frames = [core.LidarFrame(info, kinds) for info, kinds in zip(infos, types, strict=True)]
    luts = [core.XYZLut(info, use_extrinsics=False) for info in infos]
    out: dict[str, Any] = {}
    counts = [0] * len(infos)
    for index, packet in source:
        if not isinstance(packet, core.LidarPacket) or not batchers[index].batch(packet, frames[index]):
            continue
        frame, info, prefix = frames[index], infos[index], f"{index}_{counts[index]}_"
        for name in frame.fields:
            out[prefix + name] = np.array(frame.field(name))
        out[prefix + "status"] = np.array(frame.status)
        out[prefix + "frame_id"] = np.array(frame.frame_id)
        for name in ("RANGE", "RANGE2"):
            if name in frame.fields:
                out[prefix + "xyz_" + name] = core.destagger(info, luts[index](frame.field(name))).astype(np.float32)
        counts[index] += 1
        frames[index] = core.LidarFrame(info, types[index])
    out["sweeps"] = np.array(counts)
    return out


def describe_info(path: str) -> dict[str, Any]:
    """What the vendor's SensorInfo makes of a metadata file."""
    info = core.SensorInfo(Path(path).read_text())
    data_format = info.format
    return {
        "profile": str(data_format.udp_profile_lidar),
        "pixels_per_column": data_format.pixels_per_column,
        "columns_per_frame": data_format.columns_per_frame,
        "columns_per_packet": data_format.columns_per_packet,
        "column_window": list(data_format.column_window),
        "pixel_shift_by_row": [int(value) for value in data_format.pixel_shift_by_row],
        "fps": data_format.fps,
        "beam_to_lidar_transform": np.asarray(info.beam_to_lidar_transform).tolist(),
        "lidar_to_sensor_transform": np.asarray(info.lidar_to_sensor_transform).tolist(),
        "packet_size": core.PacketFormat(info).lidar_packet_size,
    }


def main(plan_path: str) -> int:
    plan = json.loads(Path(plan_path).read_text())
    for capture in plan["captures"]:
        write_capture(capture)
        np.savez(capture["path"] + ".npz", **read_capture(capture))
    infos = {name: describe_info(path) for name, path in plan.get("infos", {}).items()}
    Path(plan["infos_out"]).write_text(json.dumps(infos))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
