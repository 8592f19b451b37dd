"""Bad-input corpus, the machine says no: a full disk (ENOSPC), no permission (EPERM) and the
file size limit (EFBIG, ``ulimit -f`` in a real process) give one ``error:`` line, exit 2, and leave
nothing behind: no temp file, no half file, no folder made for it (tests/_hostile.py).

As root (this CI) ``chmod`` does not stop a write, so ENOSPC and EPERM are raised where the bytes
go to disk (``os.fsync`` and ``tempfile.mkstemp`` of every atomic write); EFBIG is real:
``RLIMIT_FSIZE`` in a child process with ``SIGXFSZ`` ignored.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from _hostile import Outcome, assert_refused, build_world, fresh, kdil, tree_digest

S = ("--root", "sessions")
COMMANDS: dict[str, tuple[str, ...]] = {
    "export_default": ("export-template", "s", "--name", "mug", *S),
    "export_out_folder": ("export-template", "s", "--name", "mug", "--out", "new/deeper", *S),
    "export_out_file": ("export-template", "s", "--name", "mug", "--out", "x/mug.json", *S),
    "render": ("sim", "render", "--task", "mug", "--out", "pics/f.png"),
    "session_new": ("session", "new", "n", "--roles", "a,b", *S),
    "session_new_preset": ("session", "new", "n", "--preset", "tool", *S),
    "replay_save": ("replay", "x.rrd", "--save", "out/y.rrd"),
}
"""Commands that write (through the atomic writer) and the files they would make."""
EFBIG_COMMANDS: dict[str, tuple[tuple[str, ...], int]] = {
    "export_default": (COMMANDS["export_default"], 512),
    "export_out_file": (COMMANDS["export_out_file"], 512),
    "render": (COMMANDS["render"], 64 * 1024),
    "session_new": (COMMANDS["session_new"], 256),
    "generate": (("sim", "generate", "--task", "mug", "--episodes", "1", "--out", "d/x.zarr"), 64 * 1024),
    "replay_save": (COMMANDS["replay_save"], 2048),
}
"""Command and file size limit (bytes): below what the command writes."""


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import rerun as rr

    world = build_world(tmp_path_factory.mktemp("pristine"))
    recording = rr.RecordingStream("kdil-test")
    recording.save(str(world / "x.rrd"))  # a small recording (~6 kB) for replay --save
    recording.log("world/points", rr.Points3D([[0, 0, 0], [1, 1, 1]]))
    recording.disconnect()
    assert (world / "x.rrd").stat().st_size > 2048
    return world


def _fail(code: int):
    def refuse(*args, **kwargs):
        raise OSError(code, os.strerror(code))
    return refuse


@pytest.mark.parametrize("code", ["ENOSPC", "EPERM", "EDQUOT"])
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_write_the_system_refuses(command: str, code: str, pristine: Path, tmp_path: Path, monkeypatch) -> None:
    world = fresh(pristine, tmp_path)
    before = tree_digest(world)
    number = getattr(errno, code)
    if code == "EPERM":
        monkeypatch.setattr(tempfile, "mkstemp", _fail(number))
    else:
        monkeypatch.setattr(os, "fsync", _fail(number))
    assert_refused(kdil(*COMMANDS[command], cwd=world), before, world, os.strerror(number))


def _limit(size: int):
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))
    return apply


@pytest.mark.parametrize("command", sorted(EFBIG_COMMANDS))
def test_the_file_size_limit(command: str, pristine: Path, tmp_path: Path) -> None:
    world = fresh(pristine, tmp_path)
    before = tree_digest(world)
    args, size = EFBIG_COMMANDS[command]
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    done = subprocess.run([sys.executable, "-m", "kdil_studio.cli", *args], cwd=world, capture_output=True,
                          text=True, timeout=300, preexec_fn=_limit(size), env=env)
    assert_refused(Outcome(done.returncode, done.stdout, done.stderr), before, world, "File too large")


TRAIN = ("train", "d", "--obs", "oracle", "--tiny", "--steps", "20", "--run", "r", "--root", "sessions")
"""A tiny policy trained on oracle keypoints of two drawer demonstrations (checkpoints every 10 steps)."""


@pytest.fixture(scope="module")
def drawer_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.sim.experts import run_expert_episode
    from kdil_studio.sim.presets import create_preset_session

    world = tmp_path_factory.mktemp("drawer")
    create_preset_session("d", "drawer", world / "sessions")
    demos = [run_expert_episode("drawer", seed=s, render=False) for s in range(2)]
    ds = EpisodeDataset.create(world / "sessions" / "d" / "drawer_seen.zarr", demos[0].cameras)
    for demo in demos:
        ds.append(demo)
    return world


@pytest.mark.parametrize("code", ["ENOSPC", "EPERM"])
def test_train_the_system_refuses_leaves_no_run(code: str, drawer_world: Path, tmp_path: Path,
                                                 monkeypatch, one_torch_thread) -> None:
    world = fresh(drawer_world, tmp_path)
    before = tree_digest(world)
    number = getattr(errno, code)
    monkeypatch.setattr(*((tempfile, "mkstemp") if code == "EPERM" else (os, "fsync")), _fail(number))
    assert_refused(kdil(*TRAIN, cwd=world), before, world, os.strerror(number))


def test_train_stopped_by_a_full_disk_at_a_checkpoint_resumes(drawer_world: Path, tmp_path: Path) -> None:
    """The disk fills while training (the file size limit stops the first checkpoint): one error line,
    no temp file; what was written reads back, and ``--resume`` on a freed disk finishes the run."""
    world = fresh(drawer_world, tmp_path)
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "kdil_studio.cli", *TRAIN], cwd=world, capture_output=True,
                          text=True, timeout=300, preexec_fn=_limit(64 * 1024), env=env)
    assert "Traceback" not in done.stderr, done.stderr[-2000:]
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert done.returncode == 2 and lines[-1].startswith("error: ") and "File too large" in lines[-1], done.stderr
    run = world / "sessions" / "d" / "runs" / "r"
    assert not list(run.rglob("*.tmp")) and not (run / "checkpoints" / "latest.pt").exists()
    json.loads((run / "run.json").read_text())
    resumed = kdil(*TRAIN, "--resume", cwd=world)
    assert resumed.code == 0, resumed.err[-2000:]
    assert (run / "checkpoints" / "latest.pt").is_file()
    whole = fresh(drawer_world, tmp_path / "uninterrupted")
    assert kdil(*TRAIN, cwd=whole).code == 0

    def losses(folder: Path) -> list[tuple[int, float]]:
        rows = map(json.loads, (folder / "sessions" / "d" / "runs" / "r" / "metrics.jsonl").read_text().splitlines())
        return [(r["step"], r["loss"]) for r in rows if "loss" in r]

    assert losses(world) == losses(whole) and losses(world)[-1][0] == 20  # as if it had never stopped
