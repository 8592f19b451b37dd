"""What timings depend on: numpy's BLAS kept to one thread, the steal-time meter the timing
benchmarks report, and the matching-speed bench on a tiny case."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from kdil_studio.bench import matching_speed
from kdil_studio.bench.host import StealMeter, cpu_ticks, describe_steal

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_importing_the_package_puts_numpy_blas_on_one_thread_and_leaves_torch_alone():
    probe = (
        "import json, numpy, torch; torch.set_num_threads(2); import kdil_studio; "
        "from threadpoolctl import threadpool_info; "
        "print(json.dumps([[i['filepath'], i['num_threads']] for i in threadpool_info() if i['user_api'] == 'blas']"
        " + [['torch', torch.get_num_threads()]]))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    threads = dict(json.loads(out))
    assert threads.pop("torch") == 2
    numpy_blas = [n for path, n in threads.items() if "numpy" in path]
    assert numpy_blas == [1]


def _stat(path: Path, user: int, idle: int, steal: int) -> None:
    path.write_text(f"cpu  {user} 0 0 {idle} 0 0 0 {steal} 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")


def test_steal_meter_reads_the_share_of_stolen_ticks(tmp_path):
    stat = tmp_path / "stat"
    _stat(stat, user=100, idle=100, steal=0)
    with StealMeter(stat) as meter:
        _stat(stat, user=160, idle=120, steal=20)  # +60 user, +20 idle, +20 steal
    assert meter.percent == pytest.approx(20.0)
    assert describe_steal(meter.percent) == "CPU steal during the run 20 % (timings grow with it)"


def test_steal_meter_without_proc_stat_reports_none(tmp_path):
    assert cpu_ticks(tmp_path / "missing") is None
    with StealMeter(tmp_path / "missing") as meter:
        pass
    assert meter.percent is None and "n/a" in describe_steal(None)
    if Path("/proc/stat").exists():
        assert len(cpu_ticks()) == 8


def test_matching_speed_case_times_every_method_and_the_peer():
    rows, peer = matching_speed.run_case(10_000, 12, 32, repeats=2)
    assert [r["method"] for r in rows] == ["top1", "coarse", "fine"]
    assert all(r["median_ms"] > 0 and r["n_points"] == 10_000 for r in rows + [peer])
    by = {r["method"]: r for r in rows}
    assert by["fine"]["error_mm"] < 10 and by["top1"]["error_mm"] > 30 and peer["error_mm"] > 30
