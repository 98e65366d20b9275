"""A node process started as a user starts one, and stopped as Ctrl-C stops it, for the tests that
run nodes in processes of their own."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

#: bound on a clean shutdown after SIGINT; a hang, never a speed assertion
STOP_TIMEOUT_S = 60.0


def start_node_process(command: list[str], cwd: Path) -> subprocess.Popen[str]:
    """Starts ``command`` with this session's ROS environment, its output collected as text."""
    return subprocess.Popen(command, cwd=cwd, env=dict(os.environ), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip


def interrupt(process: subprocess.Popen[str]) -> str:
    """Sends SIGINT, waits for the exit and returns the output; a process that hangs is killed, so
    its return code tells the test it did not stop cleanly."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        output, _ = process.communicate(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
    return output
