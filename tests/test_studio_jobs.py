"""Background jobs of the studio (kdil_studio.studio.jobs): real ``kdil-studio train`` and
``rollout`` processes on the one-episode mug session of test_studio_state.py.

The jobs run the real command line with ``train --tiny`` (the small smoke-test network)
and ``rollout --time-limit 12``, so a run takes seconds. A "server restart" is a new
:class:`JobManager` on the same folder.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import numpy as np
import pytest

from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.io import atomic_write_json
from kdil_studio.policy.run import read_metrics
from kdil_studio.studio.jobs import Job, JobManager, _process_start
from test_studio_state import make_session, studio_data  # noqa: F401  (shared fixtures)

@pytest.fixture(autouse=True)
def one_thread_jobs(monkeypatch):
    """Jobs inherit one torch thread: on a shared 2-core machine more threads only contend."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def wait_job(jobs: JobManager, job_id: str, timeout: float = 150.0) -> Job:
    """The job once it is no longer running."""
    end = time.time() + timeout
    while time.time() < end:
        job = jobs.job(job_id)
        if job.status != "running":
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} still running after {timeout} s: {jobs.log_tail(jobs.job(job_id))}")


def test_train_job_finishes_then_rollouts_record_every_episode(tmp_path, studio_data):  # noqa: F811
    folder = make_session(tmp_path, "s", studio_data, preset="mug")
    jobs = JobManager(folder)
    with pytest.raises(NotFoundError, match="has no checkpoint"):
        jobs.start_rollout("mug_oracle_s0", episodes=1)

    job = jobs.start_train("oracle", steps=30, seed=0, tiny=True)
    assert job.run == "mug_oracle_s0" and job.status == "running" and job.pid > 0
    assert job.argv[:3] == (sys.executable, "-m", "kdil_studio.cli")
    assert job.argv[3:] == ("train", "s", "--obs", "oracle", "--steps", "30", "--seed", "0",
                            "--device", "cpu", "--root", str(tmp_path.resolve()), "--tiny")
    record = json.loads((folder / "jobs" / f"{job.id}.json").read_text())
    assert record["kind"] == "train" and record["pid"] == job.pid and record["status"] == "running"
    with pytest.raises(InputError, match="already training"):
        jobs.start_train("oracle", steps=30, seed=0)

    done = wait_job(jobs, job.id)
    assert (done.status, done.returncode) == ("finished", 0), jobs.log_tail(done)
    progress = jobs.train_progress(done)
    assert (progress.steps, progress.done, progress.fraction) == (30, 30, 1.0)
    assert progress.step.tolist() == [10, 20, 30]  # tiny_config logs every 10 steps
    assert np.all(np.isfinite(progress.loss)) and progress.loss.min() > 0
    assert progress.seconds_per_step is not None and progress.seconds_per_step > 0
    assert progress.first_chunk is not None and progress.first_chunk["t0_pos_mm"] > 0  # the final checkpoint's
    assert "first chunk on the demos:" in jobs.log_tail(done)  # the train command's last line
    assert json.loads((folder / "jobs" / f"{job.id}.json").read_text())["status"] == "finished"
    with pytest.raises(InputError, match="already holds a checkpoint"):
        jobs.start_train("oracle", steps=30, seed=0)
    with pytest.raises(InputError, match="no checkpoint to resume"):
        jobs.start_train("oracle", steps=30, seed=1, resume=True)
    assert jobs.runs() == ["mug_oracle_s0"]

    with pytest.raises(InputError, match="runtime must be one of torch, onnx"):
        jobs.start_rollout("mug_oracle_s0", episodes=1, runtime="tensorrt")
    with pytest.raises(InputError, match=r"re-match every must be an integer in \[1, 100000\]"):
        jobs.start_rollout("mug_oracle_s0", episodes=1, rematch_every=0)
    closed = jobs.start_rollout("mug_oracle_s0", episodes=1, seed=9, time_limit=12, rematch_every=8)
    assert closed.argv[-2:] == ("--rematch-every", "8") and closed.output.endswith("seen_s9_rematch8.json")
    closed = wait_job(jobs, closed.id)
    assert (closed.status, closed.returncode) == ("finished", 0), jobs.log_tail(closed)
    # a closed-loop rollout: the first frame, and step 8 of 12 unless the tiny policy's gripper closed by then
    assert json.loads((folder / closed.output).read_text())["rematch_every"] == 8
    assert jobs.rollout_progress(closed).rows[0]["observations"] in (1, 2)
    roll = jobs.start_rollout("mug_oracle_s0", episodes=2, instances="seen", seed=5, time_limit=12)
    assert roll.argv[-4:] == ("--runtime", "torch", "--time-limit", "12")
    with pytest.raises(InputError, match="already running"):
        jobs.start_rollout("mug_oracle_s0", episodes=1, instances="seen", seed=5)
    done = wait_job(jobs, roll.id)
    assert (done.status, done.returncode) == ("finished", 0), jobs.log_tail(done)
    result = jobs.rollout_progress(done)
    assert result.complete and (result.episodes, result.done) == (2, 2)
    assert [r["seed"] for r in result.rows] == [5, 6] and all(1 <= r["steps"] <= 12 for r in result.rows)
    assert result.successes == sum(r["success"] for r in result.rows)
    for r in result.rows:  # every episode was recorded, inside the session
        assert (folder / r["rrd"]).is_file() and (folder / r["rrd"]).stat().st_size > 0
    assert [j.id for j in JobManager(folder).jobs()] == [job.id, closed.id, roll.id]


def test_a_restarted_manager_finds_a_running_job_and_stops_it(tmp_path, studio_data):  # noqa: F811
    folder = make_session(tmp_path, "s", studio_data, preset="mug")
    first = JobManager(folder)
    job = first.start_train("oracle", steps=100_000, seed=1, tiny=True)
    metrics = folder / "runs" / "mug_oracle_s1" / "metrics.jsonl"
    checkpoint = folder / "runs" / "mug_oracle_s1" / "checkpoints" / "latest.pt"
    end = time.time() + 120
    while not checkpoint.exists() and time.time() < end:  # written at step 50
        time.sleep(0.2)
    assert checkpoint.exists(), first.log_tail(job)

    again = JobManager(folder)  # the server restarted: a new manager, the process lives on
    (found,) = again.jobs("train")
    assert (found.id, found.pid, found.status) == (job.id, job.pid, "running")
    progress = again.train_progress(found)
    assert progress.steps == 100_000 and progress.done >= 50 and 0 < progress.fraction < 0.01
    assert again.runs() == ["mug_oracle_s1"]

    stopped = again.stop(job.id)
    assert stopped.status == "stopped" and stopped.stop_requested and stopped.returncode is None
    assert _process_start(job.pid) is None
    logged = len(read_metrics(metrics))
    time.sleep(0.5)
    assert len(read_metrics(metrics)) == logged < 100_000 // 2  # nothing trains any more
    assert first.job(job.id).status == "stopped"  # the record on disk says so to every manager
    with pytest.raises(InputError, match="not running"):
        again.stop(job.id)
    with pytest.raises(InputError, match="already holds a checkpoint"):
        again.start_train("oracle", steps=100_000, seed=1)


def test_a_failing_command_is_failed_with_its_error_line(tmp_path):
    from kdil_studio.sim.presets import create_preset_session

    create_preset_session("s", "mug", tmp_path)
    fail = (sys.executable, "-c", "import sys; print('working'); print('error: no such thing', file=sys.stderr); "
                                  "print('bye'); sys.exit(2)")
    jobs = JobManager(tmp_path / "s", cli=fail)
    job = wait_job(jobs, jobs.start_train("oracle", steps=3).id, timeout=30)
    assert (job.status, job.returncode) == ("failed", 2)
    assert jobs.log_tail(job) == "error: no such thing"
    assert jobs.train_progress(job).done == 0  # nothing logged


def _record(folder, **changes) -> Job:
    job = Job(id="rollout-x", kind="rollout", argv=("x",), pid=os.getpid(), pid_start=_process_start(os.getpid()),
              started=time.time() - 5, run="r", params={"episodes": 3, "instances": "seen", "seed": 0},
              log="jobs/rollout-x.log", output="runs/r/rollouts/seen_s0.json")
    job = dataclasses.replace(job, **changes)
    atomic_write_json(folder / "jobs" / f"{job.id}.json", dataclasses.asdict(job))
    return job


def test_status_is_derived_from_the_process_and_the_outputs(tmp_path):
    folder = tmp_path / "s"
    jobs = JobManager(folder)
    # A live process that is the job's (its start time matches): running, whatever the files say.
    _record(folder)
    assert jobs.job("rollout-x").status == "running"
    # The same pid with another start time is a reused pid: the job's process is gone.
    # Two of three episodes written, "complete" false, rows with and without "rrd".
    rows = [{"episode": 0, "instance": "a", "seed": 0, "success": True, "steps": 9, "reason": "success",
             "replans": 2, "rrd": "rollouts/r/seen_s0_ep000.rrd"},
            {"episode": 1, "instance": "b", "seed": 1, "success": False, "steps": 12, "reason": "time_limit",
             "replans": 2}]
    atomic_write_json(folder / "runs/r/rollouts/seen_s0.json", {"episodes": rows, "complete": False})
    job = _record(folder, pid_start=_process_start(os.getpid()) - 1)
    progress = jobs.rollout_progress(job)
    assert (progress.done, progress.successes, progress.complete) == (2, 1, False)
    assert jobs.job(job.id).status == "failed"
    # A stop was asked and the episodes are complete: finished (it ended on its own first).
    atomic_write_json(folder / "runs/r/rollouts/seen_s0.json", {"episodes": rows + [rows[1]], "complete": True})
    assert jobs.job(_record(folder, pid_start=-1, stop_requested=True).id).status == "finished"
    # A result file older than the job belongs to an earlier rollout: no rows, not finished.
    job = _record(folder, pid_start=-1, started=time.time() + 60, stop_requested=True)
    assert jobs.rollout_progress(job).done == 0 and jobs.job(job.id).status == "stopped"
    # The derived status is final and written back.
    assert json.loads((folder / "jobs/rollout-x.json").read_text())["status"] == "stopped"


def test_read_metrics_leaves_out_a_line_being_written(tmp_path):
    path = tmp_path / "metrics.jsonl"
    assert read_metrics(path) == []
    path.write_text('{"step": 10, "loss": 0.5}\n{"step": 20, "loss": 0.25}\n{"step": 30, "lo')
    assert [r["step"] for r in read_metrics(path)] == [10, 20]
