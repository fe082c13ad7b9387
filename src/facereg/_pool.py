"""Worker processes that die with the process that started the pool.

A killed parent must not leave 200 MB workers running on: every worker asks the kernel for SIGKILL
when its parent dies (Linux ``PR_SET_PDEATHSIG``) and, because a forkserver worker's parent is the
fork server (which stays up as long as any worker does), also watches the pool's owner itself
(a pidfd on Linux, else polling) and exits when it is gone. On any exception or interruption of the
owner the pool's pending work is cancelled and its workers are killed instead of awaited.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterator

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Ask the kernel to SIGKILL this process when its parent exits (Linux; no-op elsewhere)."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() == 1:   # the parent died before prctl took effect
        os._exit(1)


def exit_with(pid: int) -> None:
    """Exit this process (status 1) as soon as process `pid` has ended (a daemon thread waits for it)."""

    def wait() -> None:
        try:
            fd = os.pidfd_open(pid)
        except (AttributeError, OSError):
            fd = None
        if fd is not None:
            select.select([fd], [], [])   # readable once the process has exited
        else:
            while True:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
                except PermissionError:
                    pass
                time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=wait, name=f"exit-with-{pid}", daemon=True).start()


def _initialize(initializer: Callable[[], None] | None, owner: int) -> None:
    die_with_parent()
    if owner != os.getppid():
        exit_with(owner)
    # Ctrl+C reaches the whole process group; the parent alone decides what happens.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # The pool keeps the cores busy: no threads inside each worker (facereg.geometry.query_workers).
    os.environ.setdefault("FACEREG_THREADS", "1")
    if initializer is not None:
        initializer()


@contextlib.contextmanager
def worker_pool(workers: int, *, mp_context=None, initializer: Callable[[], None] | None = None
                ) -> Iterator[ProcessPoolExecutor]:
    """A ProcessPoolExecutor whose workers die with this process and are killed on an error here."""
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp_context, initializer=_initialize,
                               initargs=(initializer, os.getpid()))
    try:
        yield pool
    except BaseException:
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            with contextlib.suppress(Exception):
                process.kill()
        for process in processes:
            with contextlib.suppress(Exception):
                process.join(timeout=5)
        raise
    else:
        pool.shutdown(wait=True)
