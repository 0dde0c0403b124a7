"""Long-running drivers and their child processes: a child stops with its driver, and one driver at a time
holds a piece of work (a lock file), so drivers side by side never repeat or mix each other's work."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
from collections.abc import Callable
from pathlib import Path

from filelock import FileLock, Timeout


def run_child(argv: list[str], *, grace_s: float = 30.0) -> int:
    """Run one command; its exit status. If the driver is stopped meanwhile (Ctrl-C, or SIGTERM under
    :func:`sigterm_exits`), the command is stopped too (SIGTERM, then SIGKILL after ``grace_s``) before the
    driver goes: a command left running would no longer be covered by the driver's lock."""
    child = subprocess.Popen(argv)
    try:
        return child.wait()
    except BaseException:
        child.terminate()
        try:
            child.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        raise


def signal_raiser(make_exception: Callable[[int], BaseException]):
    """A signal handler that raises ``make_exception(signum)`` in the main thread, but never inside a
    finalizer (``__del__``): Python prints and drops an exception raised there, so the stop would be lost and
    the object left half torn down (a SAPIEN scene interrupted so hangs the next reset). Caught inside one,
    the signal is sent again 50 ms later, by when the finalizer is done."""

    def handler(signum, frame):
        if _in_finalizer(frame):
            again = threading.Timer(0.05, os.kill, (os.getpid(), signum))
            again.daemon = True
            again.start()
            return
        raise make_exception(signum)

    return handler


def _in_finalizer(frame) -> bool:
    while frame is not None:
        if frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


@contextlib.contextmanager
def sigterm_exits():
    """While inside, SIGTERM raises SystemExit (143) in the main thread, so ``finally`` blocks and
    :func:`run_child` clean up; elsewhere (another thread) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    previous = signal.signal(signal.SIGTERM, signal_raiser(lambda signum: SystemExit(128 + signum)))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def exclusive(lock_path: Path, on_wait: Callable[[], None] = lambda: None):
    """Hold the lock file ``lock_path`` while inside; if another process holds it, call ``on_wait`` once and
    wait for it. The lock goes with the process that holds it, however that process ends."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(lock_path)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        on_wait()
        lock.acquire()
    try:
        yield
    finally:
        lock.release()
