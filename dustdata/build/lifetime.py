"""The build's child processes live no longer than the build.

A pool worker is forked by the fork server, not by the build, and the fork server
outlives a killed build (every worker holds its "alive" pipe open). So a worker
watches the build process itself: it exits the moment the build ends (a pidfd on
Linux, polling elsewhere), and on Linux it also asks the kernel for SIGKILL when its
own parent, the fork server, dies. The fork server and the resource tracker then
see their pipes close and exit too.

The build turns SIGINT and SIGTERM into a prompt exit: it kills its workers first,
then unwinds with the usual exit code (``KeyboardInterrupt``, 130, for SIGINT;
``SystemExit(143)`` for SIGTERM), so temporary files are dropped and the lock released.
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
from contextlib import contextmanager
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from types import FrameType

#: ``prctl`` option of Linux's <sys/prctl.h>: the signal to get when the parent dies.
_PR_SET_PDEATHSIG = 1
#: How often a worker without pidfd support looks whether the build still runs.
_POLL_S = 0.1
#: Exit status of a worker that outlived its build.
ORPHAN_EXIT = 1


def end_with(build_pid: int) -> None:
    """Initializer of a build's worker process: end it as soon as process ``build_pid`` ends."""
    _kill_me_when_my_parent_dies()
    watch = threading.Thread(target=_exit_when_ended, args=(build_pid,), name="dustdata-build-watch", daemon=True)
    watch.start()


def _kill_me_when_my_parent_dies() -> None:
    """Linux: SIGKILL this process when its parent dies (``prctl(PR_SET_PDEATHSIG)``)."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def _exit_when_ended(pid: int) -> None:
    """Block until process ``pid`` has ended, then end this process at once."""
    try:
        handle = os.pidfd_open(pid)
    except (AttributeError, OSError):  # not Linux 5.3+, or the build is already gone
        while _exists(pid):
            time.sleep(_POLL_S)
    else:
        select.select([handle], [], [])  # a pidfd turns readable when its process ends
    os._exit(ORPHAN_EXIT)


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextmanager
def exit_on_signals(stop_children: Callable[[], None]) -> Iterator[None]:
    """While the block runs, SIGINT and SIGTERM first call ``stop_children``, then end the build.

    Signals reach only the main thread; called from another thread this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handle(number: int, _frame: FrameType | None) -> None:
        stop_children()
        if number == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + number)

    previous = {number: signal.signal(number, handle) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, signal.SIG_DFL if handler is None else handler)
