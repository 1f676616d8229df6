"""What every script in bench/ shares: the clock around a call and the machine it ran on.

The scripts run as ``python bench/<script>.py``, so this folder is on ``sys.path``.
"""
from __future__ import annotations

import os
import platform
import time


def timed(fn, repeats: int):
    """(wall times [s] of `repeats` calls of `fn`, the last call's result)."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return times, result


def _version(module: str):
    try:
        return __import__(module).__version__
    except ImportError:
        return None


def machine(**versions) -> dict:
    """Where the numbers were measured: platform, CPU model and count, the 1-minute load at
    the start, the Python and package versions (`versions`: more name -> version), the date."""
    cpu = ""
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo").read().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"platform": platform.platform(), "cpu": cpu or platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "python": platform.python_version(),
            **{name: _version(name) for name in ("numpy", "scipy", "numba", "fmpy")}, **versions,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
