"""CPU and size of encoding a store's point files under Parquet settings, warm and in-process: run as a script.

Reads every part file of a built store (``points/recording=*/part-00000.parquet``)
into memory, then, ``--repeats`` times, encodes them again, in row groups of
``ROW_GROUP_POINTS`` and in chunks of a frame's size (as ``RecordingWriter``
hands them over), into memory under each setting below, alternating setting
by setting so that all meet the same load:

- ``store``: this checkout's ``_write_options`` (what a build writes);
- ``delta, level 1``: main before branch store-cost (DELTA_BINARY_PACKED on
  ``frame``, ``column`` and ``t_ns``, zstd level 1 on every column);
- ``lz4 on 4-byte``: this checkout's encodings with lz4 instead of zstd on the
  4-byte columns (the next trade of bytes for CPU, not taken).

Prints per setting the thread CPU seconds (best and median; pyarrow encodes
on the calling thread), bytes per point and whether every table reads back
equal. With ``--columns``, the same for each column alone under ``store`` and
``delta, level 1``. The whole command's figures are ``step_profile.py``'s.

Usage: python benchmarks/store_encoding.py STORE [--repeats N] [--columns]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.dataset.store import POINTS_DIR, ROW_GROUP_POINTS, _write_options

#: Points a frame hands to the writer, about (an OS0-128 x 1024 sweep after filtering: 17 k).
FRAME_POINTS = 17_000
_DELTA = ("frame", "column", "t_ns")
_WIDE_BYTES = 4


def _main_options(schema: pa.Schema) -> dict[str, Any]:
    options = _write_options(schema)
    encodings = {name: value for name, value in options["column_encoding"].items() if name not in _DELTA}
    return options | {
        "column_encoding": encodings | dict.fromkeys(_DELTA, "DELTA_BINARY_PACKED"),
        "compression_level": 1,
    }


def _lz4_options(schema: pa.Schema) -> dict[str, Any]:
    options = _write_options(schema)
    codecs = {field.name: "lz4" if field.type.byte_width == _WIDE_BYTES else "zstd" for field in schema}
    levels = {name: level for name, level in options["compression_level"].items() if codecs[name] == "zstd"}
    return options | {"compression": codecs, "compression_level": levels}


SETTINGS = {"store": _write_options, "delta, level 1": _main_options, "lz4 on 4-byte": _lz4_options}


def encode(table: pa.Table, options: dict[str, Any]) -> tuple[float, pa.Buffer]:
    """Thread CPU seconds of writing ``table`` with ``options``, and the file's bytes."""
    chunked = pa.Table.from_batches(table.to_batches(max_chunksize=FRAME_POINTS))
    sink = pa.BufferOutputStream()
    started = time.thread_time()
    with pq.ParquetWriter(sink, table.schema, **options) as writer:
        for start in range(0, table.num_rows, ROW_GROUP_POINTS):
            group = chunked.slice(start, ROW_GROUP_POINTS)
            writer.write_table(group, row_group_size=group.num_rows)
    return time.thread_time() - started, sink.getvalue()


def measure(tables: list[pa.Table], settings: dict[str, Any], repeats: int) -> None:
    """Print each setting's CPU (best, median), bytes per point and read-back check, alternated."""
    points = sum(table.num_rows for table in tables)
    seconds: dict[str, list[float]] = {name: [] for name in settings}
    sizes: dict[str, int] = {}
    exact: dict[str, bool] = {}
    for _ in range(repeats):
        for name, options_of in settings.items():
            total, size, same = 0.0, 0, True
            for table in tables:
                spent, data = encode(table, options_of(table.schema))
                total += spent
                size += data.size
                same = same and pq.read_table(pa.BufferReader(data)).equals(table)
            seconds[name].append(total)
            sizes[name], exact[name] = size, same
    for name in settings:
        best, middle = min(seconds[name]), statistics.median(seconds[name])
        print(
            f"  {name:16s} CPU best {best:.3f} s, median {middle:.3f} s; {sizes[name] / points:6.3f} B/point"
            f" ({sizes[name] / 1e6:.1f} MB){'' if exact[name] else '  NOT EQUAL on reading back'}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--columns", action="store_true", help="also each column alone")
    args = parser.parse_args()
    parts = sorted((args.store / POINTS_DIR).glob("recording=*/part-00000.parquet"))
    tables = [pq.read_table(part).combine_chunks() for part in parts]
    points = sum(table.num_rows for table in tables)
    print(f"{len(parts)} part files, {points:,} points; thread CPU of encoding them, alternated x {args.repeats}:")
    measure(tables, SETTINGS, args.repeats)
    if args.columns:
        for column in tables[0].schema.names:
            print(f"column {column}:")
            alone = [table.select([column]) for table in tables]
            measure(alone, {name: SETTINGS[name] for name in ("store", "delta, level 1")}, args.repeats)


if __name__ == "__main__":
    main()
