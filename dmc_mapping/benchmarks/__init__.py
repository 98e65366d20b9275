"""Stage benchmarks behind ``dmc-mapping bench``: figures printed as ratios measured in one run."""

from __future__ import annotations

from pathlib import Path


def process_memory_mb(pid: int, field: str = "VmRSS") -> float:
    """A process's memory from ``/proc/<pid>/status`` in MB (``VmRSS`` now, ``VmHWM`` its peak); NaN
    when the process or the field is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")
