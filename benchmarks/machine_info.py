"""The machine description every benchmark prints and stores beside its results."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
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


def timed_subprocess(command: list, log_path: Path | None = None, env: dict | None = None) -> tuple[float, float]:
    """(wall s, peak resident memory GB) of one command run to completion.

    The peak is the command's own: GNU time's %M where /usr/bin/time exists, else os.wait4. Not
    wait4 alone: on Linux a forked child's maximum RSS starts at its parent's resident size (the
    pages it shares before exec count), so a benchmark holding 4 GB of arrays would report every
    command it runs as at least 4 GB. Output goes to log_path (or is discarded); RuntimeError with
    its tail when the command fails. env: the command's environment (default: this one's)."""
    command = [str(c) for c in command]
    gnu_time = Path("/usr/bin/time")
    with tempfile.TemporaryDirectory() as scratch:
        peak_file = Path(scratch) / "peak_kb"
        wrapped = [str(gnu_time), "-f", "%M", "-o", str(peak_file), *command] if gnu_time.exists() else command
        with open(log_path or os.devnull, "w") as log:
            t0 = time.perf_counter()
            proc = subprocess.Popen(wrapped, stdout=log, stderr=subprocess.STDOUT, env=env)
            _, status, usage = os.wait4(proc.pid, 0)
            wall = time.perf_counter() - t0
        if os.waitstatus_to_exitcode(status) != 0:
            tail = Path(log_path).read_text()[-3000:] if log_path else ""
            raise RuntimeError(f"{shlex.join(command)} failed (exit {os.waitstatus_to_exitcode(status)}):\n{tail}")
        peak_kb = int(peak_file.read_text().split()[-1]) if gnu_time.exists() else usage.ru_maxrss
    return wall, peak_kb / 2**20
