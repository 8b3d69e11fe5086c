"""The machine description every benchmark prints and stores beside its results."""

from __future__ import annotations

import os
import platform
import shlex
import sys
from pathlib import Path


def _first_field(path: str, key: str) -> str | None:
    try:
        return next(line.split(":", 1)[1].strip() for line in Path(path).read_text().splitlines()
                    if line.startswith(key))
    except (OSError, StopIteration):
        return None


def machine() -> dict:
    """Platform, CPU model, logical CPU count, total memory (GB) and Python version."""
    memory = _first_field("/proc/meminfo", "MemTotal")
    return {"platform": platform.platform(), "cpu": _first_field("/proc/cpuinfo", "model name") or "unknown CPU",
            "cpu_count": os.cpu_count(), "memory_gb": round(int(memory.split()[0]) / 2**20, 1) if memory else None,
            "python": platform.python_version()}


def report_lines(script: str) -> list[str]:
    """The '- command:' and '- machine:' lines of a results file, for benchmarks/``script`` run
    with this process's arguments."""
    info = machine()
    command = " ".join(map(shlex.quote, [".venv/bin/python", f"benchmarks/{script}", *sys.argv[1:]]))
    return [f"- command: `{command}`",
            f"- machine: {info['platform']}, {info['cpu']}, {info['cpu_count']} logical cores, Python {info['python']}"]
