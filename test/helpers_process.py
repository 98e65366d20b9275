"""A node process started as a user starts one, and stopped as Ctrl-C stops it, for the tests that
run nodes in processes of their own."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

#: bound on a clean shutdown after SIGINT; a hang, never a speed assertion
STOP_TIMEOUT_S = 60.0
#: bound on a process's start until it handles the stop signals itself
SIGNALS_TIMEOUT_S = 60.0


def start_node_process(command: list[str], cwd: Path) -> subprocess.Popen[str]:
    """Starts ``command`` with this session's ROS environment, its output collected as text."""
    return subprocess.Popen(command, cwd=cwd, env=dict(os.environ), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip


def interrupt(process: subprocess.Popen[str], signum: int = signal.SIGINT) -> str:
    """Sends SIGINT (or ``signum``), waits for the exit and returns the output; a process that hangs
    is killed, so its return code tells the test it did not stop cleanly."""
    if process.poll() is None:
        process.send_signal(signum)
    try:
        output, _ = process.communicate(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
    return output


def takes_stop_signals(process: subprocess.Popen[str]) -> bool:
    """Waits until the process catches SIGTERM (Python leaves it to the default action, so a caught
    SIGTERM means ``ros.node_main`` handles the stop signals now); False if it exits or never does."""
    mask = 1 << (signal.SIGTERM - 1)
    deadline = time.monotonic() + SIGNALS_TIMEOUT_S
    while process.poll() is None and time.monotonic() < deadline:
        try:
            status = Path(f"/proc/{process.pid}/status").read_text()
        except OSError:
            return False
        caught = next((line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), "0")
        if int(caught, 16) & mask:
            return True
        time.sleep(0.005)
    return False
