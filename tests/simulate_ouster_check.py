"""Decode a capture with the vendor's ouster-sdk and compare it with the images that were encoded.

Runs under the separate interpreter that has ``ouster-sdk`` (never imported by
dustdata): ``python simulate_ouster_check.py CAPTURE META EXPECTED.npz``. Prints one
JSON line with what was compared; exits 1 on the first mismatch.
"""

from __future__ import annotations

import json
import sys

import numpy as np
from ouster.sdk import core, open_source

FIELDS = {
    "RANGE": ("range_mm", 0),
    "RANGE2": ("range_mm", 1),
    "REFLECTIVITY": ("reflectivity", 0),
    "REFLECTIVITY2": ("reflectivity", 1),
    "SIGNAL": ("signal", 0),
    "SIGNAL2": ("signal", 1),
}


def main(capture: str, meta: str, expected_path: str) -> int:
    expected = np.load(expected_path)
    source = open_source(capture, meta=[meta], collate=False)
    info = source.sensor_info[0]
    scans = [frame for frame_set in source for frame in frame_set.valid_frames()]
    report = {
        "scans": len(scans),
        "expected": len(expected["frame_id"]),
        "fields": [],
        "profile": str(info.format.udp_profile_lidar),
    }
    # ouster-sdk may hold back the last sweep until the next one begins
    if not len(expected["frame_id"]) - 1 <= len(scans) <= len(expected["frame_id"]) or not scans:
        print(json.dumps(report | {"error": "scan count differs"}))
        return 1
    for index, scan in enumerate(scans):
        if int(scan.frame_id) != int(expected["frame_id"][index]):
            print(json.dumps(report | {"error": f"scan {index}: frame_id {scan.frame_id}"}))
            return 1
        if not np.array_equal(scan.timestamp.astype(np.int64), expected["column_timestamp_ns"][index]):
            print(json.dumps(report | {"error": f"scan {index}: column timestamps differ"}))
            return 1
        compared = []
        for name in scan.fields:
            if name in FIELDS:
                array, echo = FIELDS[name]
                want = expected[array][index, echo]
            elif name == "NEAR_IR":
                want = expected["near_ir"][index]
            else:
                continue
            got = core.destagger(info, scan.field(name))
            if not np.array_equal(got.astype(np.int64), want.astype(np.int64)):
                bad = int((got.astype(np.int64) != want.astype(np.int64)).sum())
                print(json.dumps(report | {"error": f"scan {index}: {name} differs in {bad} pixels"}))
                return 1
            compared.append(name)
        report["fields"] = sorted(compared)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:4]))
