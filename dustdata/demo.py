"""``make demo``: the longest chain that exists, on built-in demo data.

Until the simulator lands this ingests the real OS0-32 dual-return capture in
``../shared/data/ouster/`` and prints its summary.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dustdata.ingest import ingest_recording
from dustdata.sources import open_source

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "ouster"
CAPTURE = SHARED / "OS-0-32-U1_v2.2.0_1024x10.pcap"


def main() -> None:
    """Ingest the demo capture into ``--out`` and print what it holds."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("demo-out"))
    args = parser.parse_args()
    print(open_source(CAPTURE).describe())  # noqa: T201 - the demo's output
    summary = ingest_recording(CAPTURE, args.out / "store")
    print(summary.describe())  # noqa: T201


if __name__ == "__main__":
    main()
