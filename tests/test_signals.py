"""A stop signal is never lost inside a finalizer: Python drops an exception raised in ``__del__``."""

import subprocess
import sys

CHILD = """
import os, signal, sys, time
from roboflow4d.processes import signal_raiser

signal.signal(signal.SIGTERM, signal_raiser(lambda signum: SystemExit(7)))
finished = []

class Held:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(100_000):  # the handler runs here, inside the finalizer
            pass
        finished.append(True)

Held()  # finalized at once
try:
    time.sleep(10)
finally:
    print("finalizer finished" if finished else "finalizer cut short", flush=True)
sys.exit(0)
"""


def test_a_signal_caught_in_a_finalizer_stops_the_program_once_the_finalizer_is_done():
    child = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60)
    assert child.returncode == 7, child.stderr
    assert child.stdout.strip() == "finalizer finished"
    assert "Exception ignored" not in child.stderr
