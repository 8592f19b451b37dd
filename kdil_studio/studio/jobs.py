"""Background jobs of a studio session: ``kdil-studio train`` and ``kdil-studio rollout`` as OS processes.

A job is the real command line (:data:`CLI` + arguments) started in its own process
session, so it outlives the server that started it; its stdout and stderr go to
``<session>/jobs/<id>.log`` and its record to ``<session>/jobs/<id>.json`` (written
atomically, the fields of :class:`Job`).

The status is derived, never trusted: a job is ``"running"`` while its pid is alive and
still the process the job started (same start time in ``/proc/<pid>/stat``, so a reused
pid is not mistaken for it; a zombie is dead). Once it is not, its outputs decide:
``"finished"`` when they are complete and written after the job started (training: the
checkpoint's step equals the configured steps; rollouts: the result JSON says
``"complete": true`` with every episode) and the exit status, when known, is 0;
otherwise ``"stopped"`` if :meth:`JobManager.stop` asked for it, else ``"failed"``. That
final status is written back to the record. The exit status is known only to the manager
that started the process; after a server restart it is ``None``.

Only paths inside the session folder are read or written. Linux only (``/proc``).
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import FormatError, InputError, KdilError, NotFoundError
from kdil_studio.io import atomic_write_json, read_json
from kdil_studio.policy.fitcheck import latest_fit
from kdil_studio.policy.run import read_metrics

CLI: tuple[str, ...] = (sys.executable, "-m", "kdil_studio.cli")
"""The ``kdil-studio`` command line of this environment (the default :attr:`JobManager.cli`)."""
JOBS_DIR = "jobs"
"""Folder of the job records and logs, inside the session folder."""
RUNS_DIR = "runs"
"""Folder of the training runs, inside the session folder (``runs/<run>/``)."""
STATUSES = ("running", "finished", "failed", "stopped")
"""A job's possible statuses (module docstring)."""


@dataclass(frozen=True)
class Job:
    """One job: its record (``jobs/<id>.json``) with the status derived when it was read."""

    id: str
    """``<kind>-<YYYYmmdd-HHMMSS>-<4 hex digits>``."""
    kind: str
    """"train" or "rollout"."""
    argv: tuple[str, ...]
    """The command line that was started."""
    pid: int
    """Process id (also its process group id)."""
    pid_start: int
    """The process's start time in clock ticks after boot (``/proc/<pid>/stat`` field 22); -1 if unread."""
    started: float
    """Unix time (s) just before the process started."""
    run: str
    """The run's name: its folder is ``runs/<run>/`` in the session."""
    params: dict[str, Any]
    """train: task, obs, steps, seed, device, resume, tiny; rollout: episodes, instances, seed, device, time_limit."""
    log: str
    """stdout + stderr, relative to the session folder."""
    output: str
    """What a finished job leaves, relative to the session folder: the checkpoint (train)
    or the result JSON (rollout)."""
    status: str = "running"
    """One of :data:`STATUSES` (module docstring)."""
    returncode: int | None = None
    """Exit status, when the manager that started the process saw it end."""
    ended: float | None = None
    """Unix time (s) the manager found the process gone."""
    stop_requested: bool = False
    """:meth:`JobManager.stop` was called."""


@dataclass(frozen=True)
class TrainProgress:
    """What a training job has logged so far (``runs/<run>/metrics.jsonl``)."""

    steps: int
    """Total optimizer steps of the run."""
    step: np.ndarray
    """(M,) int64 logged steps, increasing."""
    loss: np.ndarray
    """(M,) float64 loss at those steps."""
    seconds_per_step: float | None
    """Wall time per step between the last two log lines; None before there are two."""
    first_chunk: dict[str, float] | None = None
    """The last checkpoint's first-chunk error on the demonstrations (``t0_pos_mm``,
    ``t0_rot_deg``, ``t0_rot_deg_max``; :mod:`kdil_studio.policy.fitcheck`); None before one."""
    heldout: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    """The offline evaluation at the checkpoints so far (:mod:`kdil_studio.policy.evaluate`):
    (M,) steps, held-out action position error (mm) and held-out first-chunk position error
    (mm), float64; None for a run without held-out demonstrations."""

    @property
    def done(self) -> int:
        """The last logged step (0 before the first log line)."""
        return int(self.step[-1]) if len(self.step) else 0

    @property
    def fraction(self) -> float:
        """done / steps, in [0, 1]."""
        return min(self.done / max(self.steps, 1), 1.0)


@dataclass(frozen=True)
class RolloutProgress:
    """The episodes a rollout job has written so far (its result JSON)."""

    episodes: int
    """Episodes asked for."""
    rows: tuple[dict[str, Any], ...] = ()
    """Finished episodes: ``{"episode", "instance", "seed", "success", "steps", "reason", "replans"}``
    and, when recorded, ``"rrd"`` (relative to the session folder)."""
    complete: bool = False
    """The result file says every episode is done."""

    @property
    def done(self) -> int:
        return len(self.rows)

    @property
    def successes(self) -> int:
        return sum(bool(r.get("success")) for r in self.rows)


def _check_seed(seed: Any) -> None:
    """InputError unless ``seed`` is an integer in [0, 2**31 - 1] (the command line's bound)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= 2**31 - 1:
        raise InputError(f"seed must be an integer in [0, 2147483647], got {seed!r}")


def _process_start(pid: int) -> int | None:
    """Start time (clock ticks after boot) of a live, non-zombie process ``pid``; None otherwise."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # the name (field 2) may hold spaces and parentheses
    if fields[0] in ("Z", "X"):
        return None
    return int(fields[19])


class JobManager:
    """Starts, lists and stops the jobs of one session folder.

    Any number of managers (servers, before and after a restart) may share a folder: the
    records on disk are the state; a manager only remembers the processes it started,
    to collect their exit status.
    """

    def __init__(self, session_dir: str | Path, cli: tuple[str, ...] = CLI) -> None:
        self.session_dir = Path(session_dir).resolve()
        self.cli = tuple(cli)
        """The command line prefix of every job (tests swap in a small-network wrapper)."""
        self._children: dict[str, subprocess.Popen] = {}
        self._lock = threading.RLock()

    # ---- reading

    def jobs(self, kind: str | None = None) -> list[Job]:
        """Every job of the session (of ``kind`` when given), oldest first, statuses derived now."""
        folder = self.session_dir / JOBS_DIR
        records = []
        for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            try:
                records.append(self._load(path))
            except (KdilError, KeyError, TypeError):
                continue  # not a record this module wrote
        jobs = [self._derive(job) for job in records if kind is None or job.kind == kind]
        return sorted(jobs, key=lambda j: j.started)

    def job(self, job_id: str) -> Job:
        """The job ``job_id`` with its status derived now.

        Raises:
            NotFoundError: the session has no such job.
        """
        path = self.session_dir / JOBS_DIR / f"{job_id}.json"
        if "/" in job_id or not path.is_file():
            raise NotFoundError(f"session {self.session_dir.name} has no job {job_id!r}")
        return self._derive(self._load(path))

    def runs(self) -> list[str]:
        """Names of the session's runs that hold a checkpoint (``runs/<run>/checkpoints/latest.pt``)."""
        folder = self.session_dir / RUNS_DIR
        return sorted(d.name for d in folder.iterdir() if (d / "checkpoints" / "latest.pt").is_file()) \
            if folder.is_dir() else []

    def train_progress(self, job: Job) -> TrainProgress:
        """Steps and losses the training ``job`` has logged (tolerates a line being written)."""
        rows = read_metrics(self.session_dir / RUNS_DIR / job.run / "metrics.jsonl")
        step = np.array([r["step"] for r in rows], np.int64)
        loss = np.array([r["loss"] for r in rows], np.float64)
        rate = None
        if len(rows) >= 2 and "elapsed_s" in rows[-1] and "elapsed_s" in rows[-2]:
            dt, ds = rows[-1]["elapsed_s"] - rows[-2]["elapsed_s"], rows[-1]["step"] - rows[-2]["step"]
            rate = dt / ds if dt > 0 and ds > 0 else None  # not across a resume, where elapsed restarts
        evals = [r for r in rows if "heldout_pos_mm" in r]
        heldout = None if not evals else tuple(np.array([r[k] for r in evals], np.float64)
                                              for k in ("step", "heldout_pos_mm", "heldout_t0_pos_mm"))
        return TrainProgress(steps=int(job.params["steps"]), step=step, loss=loss, seconds_per_step=rate,
                             first_chunk=latest_fit(rows), heldout=heldout)

    def rollout_progress(self, job: Job) -> RolloutProgress:
        """The episodes the rollout ``job`` has written (none while its result file is missing or older)."""
        path = self.session_dir / job.output
        episodes = int(job.params["episodes"])
        if not _written_since(path, job.started):
            return RolloutProgress(episodes=episodes)
        try:
            data = read_json(path, "rollout result")
        except KdilError:
            return RolloutProgress(episodes=episodes)
        return RolloutProgress(episodes=episodes, rows=tuple(data.get("episodes", ())),
                               complete=bool(data.get("complete", False)))

    def log_tail(self, job: Job) -> str:
        """The job's last ``error: ...`` log line, else its last non-empty line ("" for an empty log)."""
        try:
            lines = [ln.strip() for ln in (self.session_dir / job.log).read_text(errors="replace").splitlines()]
        except FileNotFoundError:
            return ""
        lines = [ln for ln in lines if ln]
        errors = [ln for ln in lines if ln.startswith("error:")]
        return (errors or lines or [""])[-1]

    # ---- starting and stopping

    def start_train(self, obs: str, steps: int, seed: int = 0, device: str = "cpu",
                    resume: bool = False, tiny: bool = False) -> Job:
        """Start ``kdil-studio train <session> --obs --steps --seed --device [--resume] [--tiny]``
        on the session's task.

        The run is the command's default, ``runs/<task>_<obs>_s<seed>/``.

        Raises:
            InputError: ``steps`` < 1; the session declares no task; the run is being trained by
                another job; the run already holds a checkpoint (without ``resume``) or none (with it).
        """
        from kdil_studio.policy.run import default_run_name
        from kdil_studio.session.session import Session

        if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= 10**7:
            raise InputError(f"steps must be an integer in [1, 10000000], got {steps!r}")
        _check_seed(seed)
        task = Session(self.session_dir).require_task().name
        run = default_run_name(task, obs, seed)
        busy = [j for j in self.jobs("train") if j.run == run and j.status == "running"]
        if busy:
            raise InputError(f"run {run} is already training (job {busy[0].id}); stop it first")
        checkpoint = f"{RUNS_DIR}/{run}/checkpoints/latest.pt"
        has_checkpoint = (self.session_dir / checkpoint).is_file()
        if has_checkpoint and not resume:
            raise InputError(f"run {run} already holds a checkpoint; tick Resume to continue it or pick another seed")
        if resume and not has_checkpoint:
            raise InputError(f"run {run} has no checkpoint to resume; start it without Resume")
        argv = [*self.cli, "train", self.session_dir.name, "--obs", obs, "--steps", str(int(steps)),
                "--seed", str(int(seed)), "--device", device, "--root", str(self.session_dir.parent)]
        if resume:
            argv.append("--resume")
        if tiny:
            argv.append("--tiny")
        params = {"task": task, "obs": obs, "steps": int(steps), "seed": int(seed), "device": device,
                  "resume": bool(resume), "tiny": bool(tiny)}
        return self._start("train", argv, run, params, checkpoint)

    def start_rollout(self, run: str, episodes: int, instances: str = "seen", seed: int = 0,
                      device: str = "cpu", time_limit: int | None = None, runtime: str = "torch",
                      rematch_every: int | None = None) -> Job:
        """Start ``kdil-studio rollout <session>/runs/<run> --episodes --instances --seed --device
        --runtime [--time-limit] [--rematch-every]`` (closed loop when ``rematch_every`` is given).

        Raises:
            InputError: ``episodes`` < 1, ``rematch_every`` < 1, an unknown ``runtime``, or a job is already running
                these rollouts (same run, instances and seed: they write the same file).
            NotFoundError: the session has no run ``run`` with a checkpoint.
        """
        from kdil_studio.policy.onnx_chunk import check_runtime

        if isinstance(episodes, bool) or not isinstance(episodes, int) or not 1 <= episodes <= 10**5:
            raise InputError(f"episodes must be an integer in [1, 100000], got {episodes!r}")
        if rematch_every is not None and (isinstance(rematch_every, bool) or not isinstance(rematch_every, int)
                                          or not 1 <= rematch_every <= 10**5):
            raise InputError(f"re-match every must be an integer in [1, 100000] steps, got {rematch_every!r}")
        _check_seed(seed)
        check_runtime(runtime)
        if run not in self.runs():
            raise NotFoundError(f"run {run!r} has no checkpoint in {self.session_dir / RUNS_DIR}; train it first")
        from kdil_studio.policy.run import read_run_info
        from kdil_studio.sim.rollouts import simulator_of

        simulator_of(read_run_info(self.session_dir / RUNS_DIR / run), self.session_dir / RUNS_DIR / run)
        from kdil_studio.sim.rollouts import rollout_result_path

        output = rollout_result_path(Path(RUNS_DIR) / run, instances, seed, rematch_every).as_posix()
        busy = [j for j in self.jobs("rollout") if j.output == output and j.status == "running"]
        if busy:
            raise InputError(f"rollouts of {run} on {instances} instances with seed {seed} are already running "
                             f"(job {busy[0].id})")
        argv = [*self.cli, "rollout", str(self.session_dir / RUNS_DIR / run), "--episodes", str(int(episodes)),
                "--instances", instances, "--seed", str(int(seed)), "--device", device, "--runtime", runtime]
        if time_limit is not None:
            argv += ["--time-limit", str(int(time_limit))]
        if rematch_every is not None:
            argv += ["--rematch-every", str(int(rematch_every))]
        params = {"episodes": int(episodes), "instances": instances, "seed": int(seed), "device": device,
                  "time_limit": time_limit, "runtime": runtime, "rematch_every": rematch_every}
        return self._start("rollout", argv, run, params, output)

    def stop(self, job_id: str, timeout: float = 10.0) -> Job:
        """SIGTERM to the job's process group, SIGKILL after ``timeout`` s; returns the job once it is gone.

        Raises:
            InputError: the job is not running.
        """
        job = self.job(job_id)
        if job.status != "running":
            raise InputError(f"job {job_id} is not running ({job.status})")
        self._write(dataclasses.replace(job, stop_requested=True))
        for sig, wait in ((signal.SIGTERM, timeout), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(job.pid, sig)
            except ProcessLookupError:
                break
            deadline = time.monotonic() + wait
            while self._alive(job) and time.monotonic() < deadline:
                time.sleep(0.05)
            if not self._alive(job):
                break
        return self.job(job_id)

    # ---- internals

    def _start(self, kind: str, argv: list[str], run: str, params: dict[str, Any], output: str) -> Job:
        job_id = f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"
        log = f"{JOBS_DIR}/{job_id}.log"
        (self.session_dir / JOBS_DIR).mkdir(exist_ok=True)
        started = time.time()
        with open(self.session_dir / log, "wb") as out:
            process = subprocess.Popen(argv, cwd=self.session_dir, stdin=subprocess.DEVNULL, stdout=out,
                                       stderr=subprocess.STDOUT, start_new_session=True)
        pid_start = _process_start(process.pid)
        with self._lock:
            self._children[job_id] = process
        job = Job(id=job_id, kind=kind, argv=tuple(argv), pid=process.pid,
                  pid_start=-1 if pid_start is None else pid_start, started=started, run=run, params=params,
                  log=log, output=output)
        self._write(job)
        return job

    def _load(self, path: Path) -> Job:
        data = read_json(path, "job record")
        if data.get("status") not in STATUSES:
            raise FormatError(f"{path}: status must be one of {STATUSES}")
        return Job(**{**data, "argv": tuple(data["argv"])})

    def _write(self, job: Job) -> None:
        atomic_write_json(self.session_dir / JOBS_DIR / f"{job.id}.json", dataclasses.asdict(job))

    def _alive(self, job: Job) -> bool:
        """The job's process has not ended: for our own child, until it is reaped (the kernel's
        word, so its exit status is kept); otherwise while its pid lives, is no zombie and is
        the process the job started."""
        with self._lock:
            process = self._children.get(job.id)
        if process is not None:
            return process.poll() is None
        return job.pid_start >= 0 and _process_start(job.pid) == job.pid_start

    def _derive(self, job: Job) -> Job:
        with self._lock:  # one thread at a time ends a job, so its exit status is written once
            if job.status != "running" or self._alive(job):
                return job
            job = self._load(self.session_dir / JOBS_DIR / f"{job.id}.json")  # another thread may have ended it
            if job.status != "running":
                return job
            process = self._children.pop(job.id, None)
            code = None if process is None else process.returncode  # set: _alive saw it reaped
            if self._outputs_complete(job) and code in (None, 0):
                status = "finished"
            else:
                status = "stopped" if job.stop_requested else "failed"
            job = dataclasses.replace(job, status=status, returncode=code, ended=time.time())
            self._write(job)
            return job

    def _outputs_complete(self, job: Job) -> bool:
        path = self.session_dir / job.output
        if not _written_since(path, job.started):
            return False
        if job.kind == "train":
            from kdil_studio.policy.checkpoint import read_checkpoint

            try:
                return int(read_checkpoint(path)["step"]) == int(job.params["steps"])
            except KdilError:
                return False
        progress = self.rollout_progress(job)
        return progress.complete and progress.done == progress.episodes


def _written_since(path: Path, since: float) -> bool:
    """``path`` exists and was last written at or after unix time ``since``."""
    try:
        return path.stat().st_mtime >= since
    except FileNotFoundError:
        return False
