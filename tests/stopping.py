"""Stopping a real ``roboflow4d`` process as a user or a scheduler does: shared by the interruption tests.

(Not a test file: pytest collects nothing here.)"""

import os
import signal
import subprocess
import sys
import time

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def cli(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "roboflow4d.cli", *args]


def run_cli(args: list[str], **kwargs) -> subprocess.CompletedProcess:
    """Run the command to its end; it must succeed."""
    return subprocess.run(cli(args), check=True, capture_output=True, text=True, env=ENV, **kwargs)


def stop_when(args: list[str], ready, signum: int = signal.SIGTERM) -> tuple[int, str]:
    """Start the command, send ``signum`` once ``ready()`` holds; its exit code and stderr. The process is
    killed if it does not end within two minutes of the signal, so a hang fails the test and leaves nothing
    running."""
    process = subprocess.Popen(cli(args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)
    deadline = time.monotonic() + 300
    try:
        while not ready():
            assert process.poll() is None, f"the run ended before the signal: {process.stderr.read()[-2000:]}"
            assert time.monotonic() < deadline, "not ready for the signal within 5 minutes"
            time.sleep(0.05)
        process.send_signal(signum)
        _, err = process.communicate(timeout=120)
    finally:
        process.kill()
    return process.returncode, err
