"""The host under a timing benchmark: CPU steal time from ``/proc/stat`` (Linux), and
torch's thread count for the timed block.

On a shared virtual machine the hypervisor gives the vCPUs' time to other guests
("steal"); wall-clock timings then grow with it. Timing benchmarks report the share of
CPU time stolen while they ran, so a slow figure says whether the machine was.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

PROC_STAT = Path("/proc/stat")
_STEAL = 7
"""Index of the steal column in the ``cpu`` line (user nice system idle iowait irq softirq steal)."""


def cpu_ticks(path: Path = PROC_STAT) -> list[int] | None:
    """The aggregate ``cpu`` line's first eight counters (clock ticks), or None where unreadable."""
    try:
        first = path.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if len(first) < 9 or first[0] != "cpu":
        return None
    return [int(x) for x in first[1:9]]


class StealMeter:
    """``with StealMeter() as meter: ...``; then ``meter.percent`` is the share (0-100) of CPU
    ticks stolen during the block, or None where ``/proc/stat`` is unavailable."""

    def __init__(self, path: Path = PROC_STAT) -> None:
        self.path = path
        self.percent: float | None = None
        self._start: list[int] | None = None

    def __enter__(self) -> StealMeter:
        self._start = cpu_ticks(self.path)
        return self

    def __exit__(self, *exc: object) -> None:
        end = cpu_ticks(self.path)
        if self._start is None or end is None:
            return
        delta = [b - a for a, b in zip(self._start, end)]
        total = sum(delta)
        self.percent = 100.0 * delta[_STEAL] / total if total > 0 else 0.0


def describe_steal(percent: float | None) -> str:
    """``"CPU steal during the run 12 % (timings grow with it)"``, or ``n/a`` without a reading."""
    host = "n/a" if percent is None else f"{percent:.0f} %"
    return f"CPU steal during the run {host} (timings grow with it)"


@contextmanager
def torch_threads(threads: int | None) -> Iterator[int]:
    """Run the block with torch's intra-op thread count set to ``threads`` (None: leave it),
    restored afterwards; yields the count in effect."""
    import torch

    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
