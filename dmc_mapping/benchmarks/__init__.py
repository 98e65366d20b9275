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


#: the /proc/cpuinfo flags that decide which precisions are fast (BF16: avx512_bf16 or AMX; INT8: VNNI or AMX)
PRECISION_FLAGS = ("avx512f", "avx512_bf16", "avx512_vnni", "avx_vnni", "amx_bf16", "amx_int8", "amx_tile")


def cpu_conditions() -> dict[str, object]:
    """The host a figure was taken on: what OpenVINO's CPU plugin reports (name, optimization
    capabilities), the kernel's precision-relevant CPU flags, the core count and the load average,
    so a figure names the CPU it holds for (hosts without AMX or BF16 differ)."""
    import os

    from dmc_mapping.models.inference_backends import openvino_cpu

    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.partition(":")[2].split())
                break
    except OSError:
        pass
    return {"openvino": openvino_cpu(), "cpu_flags": [f for f in PRECISION_FLAGS if f in flags],
            "cpus": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()]}  # fmt: skip
