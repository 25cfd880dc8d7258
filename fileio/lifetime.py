"""Helper processes that end with the process that started them.

A ``kill -9`` of a stage must not leave its worker processes or its training child running: they
would go on writing chunk markers and checkpoints into the version's work directory beside the
rerun that resumes from them. Linux lets a process ask for a signal when its parent dies
(``prctl(PR_SET_PDEATHSIG)``); the request survives ``exec``, so a launcher such as ``torchrun``
started through ``python -m fileio.lifetime PARENT_PID -- CMD ...`` is tied too. Elsewhere the
helpers do nothing: those helpers then end only when they next talk to their dead parent.

The signal fires when the parent *thread* that started the process exits, so start tied processes
from a thread that lives as long as the work (the main thread, in this project).
"""
from __future__ import annotations

import os
import signal
import sys

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """Ask the kernel to SIGKILL this process when its parent exits; exit at once if the parent
    ``parent_pid`` is already gone (it died before the request took effect)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        os._exit(1)


def tied_command(cmd: list[str]) -> list[str]:
    """``cmd`` run so that it is killed when this process dies (``main`` below, then ``exec``)."""
    return [sys.executable, "-m", "fileio.lifetime", str(os.getpid()), "--", *cmd]


def main(argv: list[str]) -> None:
    if len(argv) < 3 or argv[1] != "--":
        raise SystemExit("usage: python -m fileio.lifetime PARENT_PID -- CMD [ARG ...]")
    die_with_parent(int(argv[0]))
    os.execvp(argv[2], argv[2:])


if __name__ == "__main__":
    main(sys.argv[1:])
