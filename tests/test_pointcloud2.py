"""PointCloud2 layouts to canonical columns: offsets, padding, byte order, times, ring and column."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dustdata.errors import BagError
from dustdata.formats.ros.bag_write import OUSTER_POINT_DTYPE, ouster_points
from dustdata.formats.ros.pointcloud2 import BeamTable, cloud_array, cloud_dtype
from dustdata.frame import UNKNOWN_INDEX, Frame
from dustdata.sources.rosbag.columns import cloud_points

OUSTER = Path(__file__).resolve().parents[2] / "shared" / "data" / "ouster"
STAMP = 1_700_000_123_456_789_000
CODES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


def message(array, *, row_padding=0, stamp_ns=STAMP, frame_id="os_sensor"):
    """A duck-typed PointCloud2 of a structured array ((rows, columns) = organized)."""
    grid = array.reshape(1, -1) if array.ndim == 1 else array
    height, width = grid.shape
    fields = []
    for name, (dtype, offset, *_) in grid.dtype.fields.items():
        base, count = (dtype.subdtype[0], dtype.subdtype[1][0]) if dtype.subdtype else (dtype, 1)
        fields.append(
            SimpleNamespace(name=name, offset=offset, datatype=CODES[f"{base.kind}{base.itemsize}"], count=count)
        )
    rows = np.ascontiguousarray(grid).view(np.uint8).reshape(height, -1)
    data = np.concatenate([rows, np.full((height, row_padding), 0xAB, np.uint8)], axis=1).reshape(-1)
    bigendian = any(dtype.byteorder == ">" for dtype, *_ in grid.dtype.fields.values())
    return SimpleNamespace(
        header=SimpleNamespace(
            stamp=SimpleNamespace(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id
        ),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=bigendian,
        point_step=grid.dtype.itemsize,
        row_step=grid.dtype.itemsize * width + row_padding,
        data=data,
        is_dense=False,
    )


def organized_cloud(rows=4, columns=6):
    rng = np.random.default_rng(7)
    xyz = rng.uniform(-20, 20, size=(3, rows, columns)).astype(np.float32)
    t = np.broadcast_to(np.arange(columns, dtype=np.uint32)[None] * 1_000_000, (rows, columns))
    cloud = ouster_points(
        xyz[0],
        xyz[1],
        xyz[2],
        intensity=rng.uniform(0, 500, (rows, columns)),
        t=t,
        reflectivity=rng.integers(0, 255, (rows, columns)),
        ambient=rng.integers(0, 3000, (rows, columns)),
    )
    cloud[1, 2]["x"] = np.nan  # invalid point: NaN
    cloud[3, 0]["range"] = 0  # invalid point: zero range
    cloud[2, 4]["z"] = np.inf  # invalid point: only one coordinate is not finite
    return cloud


def test_organized_ouster_cloud_maps_rows_columns_and_column_times():
    cloud = organized_cloud()
    points = cloud_points(message(cloud, row_padding=8), origin="bag:/ouster/points", echo=1)
    keep = np.isfinite(cloud["x"]) & np.isfinite(cloud["z"]) & (cloud["range"] > 0)
    rows, columns = np.nonzero(keep)
    assert len(points["x"]) == keep.sum() == cloud.size - 3
    np.testing.assert_array_equal(points["ring"], rows)
    np.testing.assert_array_equal(points["column"], columns)
    np.testing.assert_array_equal(points["x"], cloud["x"][keep])
    np.testing.assert_array_equal(points["range_mm"], cloud["range"][keep])
    np.testing.assert_array_equal(points["t_ns"], STAMP + cloud["t"][keep].astype(np.int64))
    np.testing.assert_array_equal(points["intensity"], cloud["intensity"][keep])
    np.testing.assert_array_equal(points["reflectivity"], cloud["reflectivity"][keep])
    np.testing.assert_array_equal(points["ambient"], cloud["ambient"][keep])
    assert set(points["echo"]) == {1}
    assert set(points["label"]) == {255}
    frame = Frame("r", 0, 0, int(points["t_ns"].min()), int(points["t_ns"].max()), points)
    assert frame.n_points == keep.sum()


def test_view_is_zero_copy_and_skips_row_padding():
    cloud = organized_cloud()
    msg = message(cloud, row_padding=12)
    view = cloud_array(msg, origin="x")
    assert np.shares_memory(view, msg.data)
    np.testing.assert_array_equal(view["range"], cloud["range"])


def test_big_endian_count_and_padding_layout():
    dtype = np.dtype(
        {
            "names": ["pad_marker", "x", "y", "z", "rgb", "ring", "time"],
            "formats": [">u1", ">f8", ">f8", ">f8", (">u1", (3,)), ">u2", ">f4"],
            "offsets": [0, 8, 16, 24, 32, 36, 40],
            "itemsize": 52,
        }
    )
    cloud = np.zeros(5, dtype=dtype)
    cloud["x"], cloud["y"], cloud["z"] = np.arange(5) + 1.0, 2.0, -3.0
    cloud["ring"] = [3, 1, 4, 1, 5]
    cloud["time"] = [-0.05, -0.04, -0.03, -0.02, 0.0]  # Velodyne-style seconds relative to the stamp
    points = cloud_points(message(cloud), origin="x")
    np.testing.assert_array_equal(points["x"], np.arange(5) + 1.0)
    np.testing.assert_array_equal(points["ring"], [3, 1, 4, 1, 5])
    assert set(points["column"]) == {UNKNOWN_INDEX}
    np.testing.assert_array_equal(
        points["t_ns"], STAMP + np.rint(cloud["time"].astype(np.float64) * 1e9).astype(np.int64)
    )
    expected_range = np.rint(np.sqrt(cloud["x"] ** 2 + 4 + 9) * 1000)
    np.testing.assert_array_equal(points["range_mm"], expected_range)


def test_absolute_time_fields_and_origin_points_dropped():
    dtype = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "time_sec", "time_nsec", "laser_id"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u4", "<u2"],
            "offsets": [0, 4, 8, 16, 20, 24, 28],
            "itemsize": 32,
        }
    )
    cloud = np.zeros(4, dtype=dtype)
    cloud["x"] = [1, 0, 2, 3]  # the second point sits at the origin: no return
    cloud["time_sec"] = [100, 100, 101, 99]
    cloud["time_nsec"] = [5, 6, 999_999_999, 0]
    points = cloud_points(message(cloud), origin="x")
    np.testing.assert_array_equal(points["t_ns"], [100 * 10**9 + 5, 101 * 10**9 + 999_999_999, 99 * 10**9])
    assert set(points["ring"]) == {UNKNOWN_INDEX}


def test_layout_errors_name_the_topic():
    good = organized_cloud()
    msg = message(good)
    msg.fields[0].datatype = 42
    with pytest.raises(BagError, match="bag:/p: field 'x' has unknown PointField datatype 42"):
        cloud_points(msg, origin="bag:/p")
    msg = message(good)
    msg.data = msg.data[:-1]
    with pytest.raises(BagError, match=r"needs \d+ bytes"):
        cloud_points(msg, origin="bag:/p")
    with pytest.raises(BagError, match="does not fit in point_step 8"):
        cloud_dtype([SimpleNamespace(name="x", offset=6, datatype=7, count=1)], 8, bigendian=False, origin="o")
    no_xyz = np.zeros(3, dtype=[("intensity", "<f4")])
    with pytest.raises(BagError, match="no x, y, z"):
        cloud_points(message(no_xyz), origin="o")
    assert OUSTER_POINT_DTYPE.itemsize == 48


def test_beam_table_recovers_ring_and_column_of_an_unorganized_ouster_cloud():
    from dustdata.formats.ouster.metadata import parse_metadata
    from dustdata.sources import open_source

    stem = "OS-0-128-U1_v2.3.0_1024x10"
    info = parse_metadata(OUSTER / f"{stem}.json")
    frame = next(iter(open_source(OUSTER / f"{stem}.pcap").frames("r", keep_partial=True)))
    p = frame.points
    flat = ouster_points(p["x"], p["y"], p["z"], range_mm=p["range_mm"], ring=np.zeros(frame.n_points))
    without_ring = flat[["x", "y", "z", "range"]]
    table = BeamTable.from_sensor_info(info)
    derived = cloud_points(message(without_ring), origin="x", beam_table=table)
    assert np.mean(derived["ring"] == p["ring"]) == 1.0
    assert np.mean(derived["column"] == p["column"]) > 0.9999
    unknown = cloud_points(message(without_ring), origin="x")
    assert set(unknown["ring"]) == set(unknown["column"]) == {UNKNOWN_INDEX}


def test_pair_built_in_one_pass_equals_the_concatenated_clouds():
    from dustdata.formats.ros.pointcloud2 import select_points
    from dustdata.sources.rosbag.columns import build_columns

    first, second = organized_cloud(), organized_cloud()
    second["x"][:, ::2] = np.nan
    second["y"][1, 1] = np.inf  # found on the gathered records, not by the screen
    one = cloud_points(message(first), origin="x", time_shift_ns=5)
    two = cloud_points(message(second), origin="x", echo=1, time_shift_ns=7)
    pair = build_columns(
        [(select_points(message(first), origin="x"), 0, 5), (select_points(message(second), origin="x"), 1, 7)]
    )
    assert list(pair) == list(one)
    for name in one:
        np.testing.assert_array_equal(pair[name], np.concatenate([one[name], two[name]]))
        assert pair[name].dtype == one[name].dtype
    assert len(two["x"]) == np.isfinite(second["x"]).sum() - 1
