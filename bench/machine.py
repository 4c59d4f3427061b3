"""The line every benchmark prints first: which CPU it ran on and how busy the machine was, because a
figure in milliseconds means little without both."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what `platform` knows."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def describe() -> str:
    """e.g. 'machine: AMD EPYC, 2 cores, load average 0.12 (1 min) at start'."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"machine: {cpu_model()}, {os.cpu_count()} cores, load average {load:.2f} (1 min) at start"
