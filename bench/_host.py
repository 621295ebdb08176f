"""The host the benches run on: the CPU's name, and the share of this VM's CPUs the host gave it
(steal and idle time from ``/proc/stat``); jax-free.

Steal is the time a virtual CPU wanted to run and the hypervisor ran another guest instead. On
the shared 2-core VMs this project runs on it stretches fixed CPU work (bench/RESULTS.md, "The
floor of a hop on this kind"), so the benches that judge a wall-clock goal print it beside it.
"""

import platform
from typing import NamedTuple


def cpu_model() -> str:
    """The CPU's model name as ``/proc/cpuinfo`` gives it (what every bench table names)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


class CpuTimes(NamedTuple):
    """Jiffies summed over all CPUs since boot."""

    idle: int  # idle + iowait
    steal: int
    total: int


def cpu_times() -> CpuTimes:
    """The current counters; zeros where ``/proc/stat`` is absent (not Linux)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return CpuTimes(0, 0, 0)
    if len(v) < 8:
        return CpuTimes(0, 0, 0)
    return CpuTimes(idle=v[3] + v[4], steal=v[7], total=sum(v[:8]))


MIN_JIFFIES = 200  # the counters tick at 100 Hz a CPU: 1 s of 2 CPUs, a 0.5 % resolution


def shares(before: CpuTimes, after: CpuTimes) -> tuple[float, float]:
    """(steal %, idle %) of all CPU time between two readings; NaN when the readings are less
    than ``MIN_JIFFIES`` apart (too coarse to read) or absent."""
    total = after.total - before.total
    if total < MIN_JIFFIES:
        return float("nan"), float("nan")
    return (
        100.0 * (after.steal - before.steal) / total,
        100.0 * (after.idle - before.idle) / total,
    )
