"""kitti.instances: typed instance tables against Arrow's own row conversions."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest

from kitti.geometry import Boxes3D
from kitti.instances import Instances, box2d_columns

ROWS = [
    {"image_id": "000001", "line": 1, "status": "ok", "loc_x": 1.0, "loc_y": 1.6, "loc_z": 10.0,
     "h": 1.5, "w": 1.6, "l": 3.9, "ry": 0.1, "z": [0.1, 0.2], "left_x1": 10.0, "left_y1": 20.0,
     "left_x2": 50.0, "left_y2": 60.0},
    {"image_id": "000001", "line": 3, "status": "no_points", "loc_x": -2.0, "loc_y": 1.7, "loc_z": 20.0,
     "h": 1.4, "w": 1.7, "l": 4.1, "ry": -1.2, "z": [0.0, 0.0], "left_x1": float("nan"),
     "left_y1": float("nan"), "left_x2": float("nan"), "left_y2": float("nan")},
    {"image_id": "000002", "line": 2, "status": "ok", "loc_x": 4.0, "loc_y": 1.5, "loc_z": 30.0,
     "h": 1.6, "w": 1.5, "l": 3.5, "ry": 3.0, "z": [1.0, -1.0], "left_x1": 100.0, "left_y1": 120.0,
     "left_x2": 150.0, "left_y2": 160.0},
]


def _same_rows(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for k in ra:
            x, y = ra[k], rb[k]
            if isinstance(x, float) and math.isnan(x):
                assert isinstance(y, float) and math.isnan(y), k
            else:
                assert x == y and type(x) is type(y), (k, x, y)


def test_to_table_equals_arrow_from_pylist() -> None:
    ours = Instances.from_rows(ROWS).to_table()
    arrow = pa.Table.from_pylist(ROWS)
    assert ours.schema == arrow.schema
    _same_rows(ours.to_pylist(), arrow.to_pylist())


def test_from_table_round_trips_rows_as_python_values() -> None:
    table = pa.Table.from_pylist(ROWS)
    inst = Instances.from_table(table)
    assert len(inst) == 3 and inst.columns == table.column_names
    _same_rows(inst.rows(), table.to_pylist())
    _same_rows(list(inst), ROWS)
    assert inst.keys() == [("000001", 1), ("000001", 3), ("000002", 2)]


def test_boxes_and_dims_match_the_rows() -> None:
    inst = Instances.from_rows(ROWS)
    np.testing.assert_array_equal(inst.boxes.array, Boxes3D.from_rows(ROWS).array)
    np.testing.assert_array_equal(inst.dims, [[r["h"], r["w"], r["l"]] for r in ROWS])


def test_box2d_reads_and_writes_its_four_columns() -> None:
    inst = Instances.from_rows(ROWS)
    left = inst.box2d("left")
    assert left.shape == (3, 4) and np.isnan(left[1]).all()
    np.testing.assert_array_equal(left[2], [100, 120, 150, 160])
    inst.with_box2d("right", left - 5)
    assert set(box2d_columns("right")) <= set(inst.columns)
    np.testing.assert_array_equal(inst.box2d("right")[[0, 2]], left[[0, 2]] - 5)


def test_select_and_by_frame_keep_row_order() -> None:
    inst = Instances.from_rows(ROWS)
    ok = inst.select(np.asarray(inst["status"]) == "ok")
    assert ok.keys() == [("000001", 1), ("000002", 2)]
    assert ok["z"] == [[0.1, 0.2], [1.0, -1.0]]
    frames = inst.by_frame()
    assert list(frames) == ["000001", "000002"]
    assert frames["000001"].keys() == [("000001", 1), ("000001", 3)]
    both = Instances.concat(frames.values())
    _same_rows(both.rows(), inst.rows())


def test_columns_of_different_lengths_are_refused() -> None:
    inst = Instances({"image_id": ["a", "b"]})
    with pytest.raises(ValueError, match="column 'line' has 3 values, the table 2 rows"):
        inst.set("line", [1, 2, 3])
    with pytest.raises(KeyError, match="no column 'score'"):
        inst["score"]


def test_an_empty_table_keeps_its_schema() -> None:
    schema = pa.schema([("image_id", pa.string()), ("score", pa.float32())])
    table = Instances().to_table(schema)
    assert table.num_rows == 0 and table.schema == schema
    assert len(Instances.from_table(table)) == 0
