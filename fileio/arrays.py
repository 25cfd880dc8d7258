"""Deterministic, atomic writers for NPZ arrays and Parquet tables.

``np.savez_compressed`` stamps every zip member with the current time, so two runs that compute
identical arrays write different bytes. Sharded runs must publish byte-identical unions, so arrays
are written here with a fixed timestamp (what ``np.load`` reads back is unchanged).
"""
from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fileio.atomic import atomic_path

_FIXED_TIME = (1980, 1, 1, 0, 0, 0)


def save_npz(path: Path | str, compress: bool | int = True, **arrays: np.ndarray) -> None:
    """Write ``arrays`` as an NPZ file byte-for-byte reproducibly, replacing ``path`` atomically.

    ``compress``: True (zlib level 6), False (stored), or a zlib level 1..9 (1 is several times
    faster for large, mostly-empty maps)."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=method) as zf:
            for name in sorted(arrays):
                buf = io.BytesIO()
                a = np.asarray(arrays[name])
                # (np.ascontiguousarray would turn 0-d scalars into 1-element vectors)
                a = a if a.flags.c_contiguous else np.ascontiguousarray(a)
                np.lib.format.write_array(buf, a, allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_TIME)
                info.compress_type = method
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue(),
                            compresslevel=None if isinstance(compress, bool) else int(compress))


def write_table(path: Path | str, rows: Sequence[Mapping[str, Any]] | pa.Table,
                schema: pa.Schema | None = None) -> pa.Table:
    """Write rows (list of dicts) or a table as Parquet, atomically; returns the table written."""
    table = rows if isinstance(rows, pa.Table) else pa.Table.from_pylist(list(rows), schema=schema)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return table
