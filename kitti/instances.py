"""Typed instance tables: one structure for the per-object tables the stages write and read.

An :class:`Instances` holds equal-length columns (numpy arrays for numbers and strings, lists for
list-valued cells such as a fit's ``z``), in the spirit of detectron2's ``Instances``, but for a
table that spans many frames: each row is one object, keyed by ``(image_id, line)`` (its label
line). The column groups that several stages share have one spelling each, here:

* a 3D box: ``loc_x, loc_y, loc_z, h, w, l, ry`` (``boxes`` -> ``Boxes3D``, ``dims`` -> (N, 3) h, w, l);
* a 2D box named ``P``: ``P_x1, P_y1, P_x2, P_y2`` (``box2d("left")`` -> (N, 4); ``with_box2d``).

``from_table`` / ``to_table`` convert to and from Arrow (the Parquet artifacts), ``from_rows`` /
``rows`` to and from the dict rows a per-item stage's chunks return.
"""
from __future__ import annotations

from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa

from kitti.geometry import Boxes3D

__all__ = ["Instances", "BOX3D_COLUMNS", "box2d_columns"]

BOX3D_COLUMNS = Boxes3D.ROW_KEYS


def box2d_columns(prefix: str) -> tuple[str, str, str, str]:
    """The four columns of the 2D box named ``prefix`` (``left`` -> ``left_x1 .. left_y2``)."""
    return (f"{prefix}_x1", f"{prefix}_y1", f"{prefix}_x2", f"{prefix}_y2")


def _column(values: Any) -> np.ndarray | list:
    if isinstance(values, np.ndarray):
        return values
    values = list(values)
    if not values:
        return []  # no dtype to infer: a schema gives the table its types
    if any(isinstance(v, (list, tuple, np.ndarray)) for v in values):
        return [list(v) if v is not None else None for v in values]
    if values and all(isinstance(v, str) for v in values):
        return np.array(values, dtype=object)
    try:
        a = np.asarray(values)
    except (TypeError, ValueError):
        return values
    return a.astype(object) if a.dtype.kind in "US" else a


class Instances:
    """Named, equal-length columns; row ``i`` of every column is object ``i``."""

    def __init__(self, columns: Mapping[str, Any] | None = None) -> None:
        self._columns: dict[str, np.ndarray | list] = {}
        self._len: int | None = None
        for name, values in (columns or {}).items():
            self.set(name, values)

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_rows(cls, rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None) -> "Instances":
        """Rows (dicts) -> columns; ``columns`` picks and orders them (default: the first row's keys)."""
        names = list(columns) if columns is not None else (list(rows[0]) if rows else [])
        out = cls({n: [r.get(n) for r in rows] for n in names})
        if not names:
            out._len = len(rows)
        return out

    @classmethod
    def from_table(cls, table: pa.Table) -> "Instances":
        """An Arrow table (a Parquet artifact read back) -> columns, list columns as lists."""
        cols: dict[str, Any] = {}
        for name in table.column_names:
            col = table.column(name)
            if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_struct(col.type):
                cols[name] = col.to_pylist()
            elif pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
                cols[name] = np.array(col.to_pylist(), dtype=object)
            else:
                cols[name] = col.to_numpy(zero_copy_only=False)
        out = cls(cols)
        out._len = table.num_rows
        return out

    # -- columns -----------------------------------------------------------------------------
    def set(self, name: str, values: Any) -> None:
        col = _column(values)
        if self._len is not None and self._columns and len(col) != self._len:
            raise ValueError(f"column {name!r} has {len(col)} values, the table {self._len} rows")
        self._columns[name] = col
        self._len = len(col)

    def __getitem__(self, name: str) -> np.ndarray | list:
        try:
            return self._columns[name]
        except KeyError:
            raise KeyError(f"no column {name!r} (columns: {', '.join(self._columns)})") from None

    def __contains__(self, name: str) -> bool:
        return name in self._columns

    @property
    def columns(self) -> list[str]:
        return list(self._columns)

    def __len__(self) -> int:
        return self._len or 0

    # -- rows --------------------------------------------------------------------------------
    def select(self, index: np.ndarray | Sequence[int] | slice) -> "Instances":
        """The rows at integer ``index`` or where a boolean mask is true, in that order."""
        idx = np.arange(len(self))[index] if isinstance(index, slice) else np.asarray(index)
        if idx.dtype == bool:
            if len(idx) != len(self):
                raise ValueError(f"mask of {len(idx)} for {len(self)} rows")
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int64).reshape(-1)
        out = Instances()
        for name, col in self._columns.items():
            out._columns[name] = col[idx] if isinstance(col, np.ndarray) else [col[i] for i in idx]
        out._len = len(idx)
        return out

    def row(self, i: int) -> dict[str, Any]:
        return {name: _python(col[i]) for name, col in self._columns.items()}

    def rows(self) -> list[dict[str, Any]]:
        return [self.row(i) for i in range(len(self))]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return (self.row(i) for i in range(len(self)))

    def keys(self) -> list[tuple[str, int]]:
        """Each row's ``(image_id, line)``: the key that joins the instance tables of one frame set."""
        return [(str(a), int(b)) for a, b in zip(self["image_id"], self["line"])]

    def by_frame(self) -> dict[str, "Instances"]:
        """The rows of each ``image_id``, in table order."""
        ids = np.asarray(self["image_id"], dtype=object)
        order: dict[str, list[int]] = {}
        for i, image_id in enumerate(ids):
            order.setdefault(str(image_id), []).append(i)
        return {k: self.select(np.array(v, np.int64)) for k, v in order.items()}

    @classmethod
    def concat(cls, parts: Iterable["Instances"]) -> "Instances":
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls()
        names = parts[0].columns
        out = cls()
        for name in names:
            cols = [p[name] for p in parts]
            out._columns[name] = (np.concatenate(cols) if all(isinstance(c, np.ndarray) for c in cols)
                                  else [v for c in cols for v in c])
        out._len = sum(len(p) for p in parts)
        return out

    # -- box column groups -------------------------------------------------------------------
    @property
    def boxes(self) -> Boxes3D:
        """The rows' 3D boxes (``loc_x .. ry``)."""
        return Boxes3D(np.stack([np.asarray(self[k], np.float64) for k in BOX3D_COLUMNS], axis=1).reshape(-1, 7))

    @property
    def dims(self) -> np.ndarray:
        """(N, 3) box sizes as (h, w, l)."""
        return np.stack([np.asarray(self[k], np.float64) for k in ("h", "w", "l")], axis=1).reshape(-1, 3)

    def box2d(self, prefix: str) -> np.ndarray:
        """(N, 4) float64 ``x1, y1, x2, y2`` of the 2D box named ``prefix`` (NaN = none)."""
        return np.stack([np.asarray(self[k], np.float64) for k in box2d_columns(prefix)], axis=1).reshape(-1, 4)

    def with_box2d(self, prefix: str, boxes: np.ndarray) -> "Instances":
        """Sets the 2D box named ``prefix`` from an (N, 4) array; returns self."""
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        for k, name in enumerate(box2d_columns(prefix)):
            self.set(name, boxes[:, k].copy())
        return self

    # -- Arrow -------------------------------------------------------------------------------
    def to_table(self, schema: pa.Schema | None = None) -> pa.Table:
        """The columns as an Arrow table, in column order (``schema`` fixes the types: an empty
        table keeps them)."""
        data = {name: (list(col) if isinstance(col, np.ndarray) and col.dtype == object else col)
                for name, col in self._columns.items()}
        if schema is not None:
            missing = [f.name for f in schema if f.name not in data]
            if missing and len(self):
                raise ValueError(f"columns {missing} missing for schema")
            return pa.table({f.name: pa.array(data.get(f.name, []), type=f.type) for f in schema}, schema=schema)
        return pa.table(data)


def _python(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value
