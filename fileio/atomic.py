"""The one atomic file writer: every artifact, manifest, table and checkpoint goes through it.

A file is written to a temp file beside its target (``.<name>.<pid>.<random>.tmp``, a name the
store sweeps away after a kill) and renamed over the target, so a reader sees the old file or the
new one, never half of one. The temp file is created with mode 0o666 less the umask, as ``open``
would: ``mkstemp``'s 0600 would survive the rename and lock a team's shared store to its writer.
"""
from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path
from typing import BinaryIO, Callable, Iterator


@contextlib.contextmanager
def atomic_path(path: Path | str, fsync: bool = False) -> Iterator[Path]:
    """Yield a temp path to write ``path``'s new content to; on success it replaces ``path``.

    ``fsync``: flush the file and its directory to disk (checkpoints, which must survive a power
    loss, not only a kill)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        yield tmp
        if fsync:
            _fsync(tmp, os.O_RDONLY)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if fsync:
        _fsync(path.parent, os.O_RDONLY)


def atomic_write_bytes(path: Path | str, data: bytes, fsync: bool = False) -> None:
    with atomic_path(path, fsync) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path | str, text: str, fsync: bool = False) -> None:
    atomic_write_bytes(path, text.encode(), fsync)


def atomic_write_with(path: Path | str, write: Callable[[BinaryIO], None], fsync: bool = False) -> None:
    """``write(handle)`` into a binary handle on the temp file (``torch.save``, ``np.save``)."""
    with atomic_path(path, fsync) as tmp, open(tmp, "wb") as handle:
        write(handle)


def _fsync(path: Path, flags: int) -> None:
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems cannot sync a directory
    finally:
        os.close(fd)
