"""Scale-out: rollouts and dataset matching on a local Ray instance (2 CPUs, started here) equal
the serial ones, also when a worker is killed mid-run; data-parallel training on 2 gloo
processes gives the single-process losses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import ray

from kdil_studio.fanout import RaySpec, Retry, ordered_map

pytestmark = pytest.mark.usefixtures("one_torch_thread")
TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray instance with 2 CPUs; this module's classes travel to its workers by value."""
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield RaySpec()
    ray.shutdown()


@pytest.fixture(scope="module")
def session_root(tmp_path_factory):
    """A drawer session with 2 rendered demonstrations, the shipped templates and an oracle run."""
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.policy.config import tiny_config
    from kdil_studio.policy.train_session import train_session
    from kdil_studio.sim.experts import run_expert_episode
    from kdil_studio.sim.presets import create_preset_session, seed_templates

    root = tmp_path_factory.mktemp("sessions")
    seed_templates(create_preset_session("tiny", "drawer", root))
    demos = [run_expert_episode("drawer", seed=s) for s in range(2)]
    ds = EpisodeDataset.create(root / "tiny" / "drawer_seen.zarr", demos[0].cameras)
    for d in demos:
        ds.append(d)
    train_session("tiny", obs="oracle", steps=2, seed=0, root=root, config=tiny_config(checkpoint_every=10),
                  run="oracle")
    return root


@dataclass(frozen=True)
class DieOnce:
    """``fn``, except that the worker given ``victim`` first SIGKILLs itself (a marker file
    makes the retry run normally)."""

    fn: Any
    victim: Any
    marker: str

    def __call__(self, item):
        if item == self.victim and not os.path.exists(self.marker):
            Path(self.marker).touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return self.fn(item)


def test_rollouts_on_ray_equal_serial_and_survive_a_killed_worker(local_ray, session_root, tmp_path):
    from kdil_studio.sim.generate import episode_plan
    from kdil_studio.sim.rollouts import EpisodeJob, describe_speed, rollout_result_path, rollout_run

    run = session_root / "tiny" / "runs" / "oracle"
    kw = dict(episodes=2, seed=7, time_limit=8)
    serial = rollout_run(run, write=False, **kw)
    on_ray = rollout_run(run, ray=local_ray, **kw)
    assert len(on_ray["episodes"]) == 2 and on_ray["episodes"] == serial["episodes"]
    assert {r["steps"] for r in serial["episodes"]} != {0}
    assert on_ray["ray"] == {"address": None, "cpus": 2.0, "retries": []} and serial["ray"] is None
    # the driver wrote the result (the serial run did not: write=False) and every recording
    assert json.loads(rollout_result_path(run, "seen", 7).read_text())["episodes"] == serial["episodes"]
    for row in on_ray["episodes"]:
        assert (session_root / "tiny" / row["rrd"]).stat().st_size > 10_000
    assert "speed-up" in describe_speed(on_ray, serial) and "episodes equal" in describe_speed(on_ray, serial)

    # a worker killed during episode 1: Ray retries it, the rows are the same, the retry is reported
    job = EpisodeJob(str(run), "seen", 7, time_limit=8)
    plan = [(i, inst, s) for i, (inst, s) in enumerate(episode_plan("drawer", "seen", 2, 7))]
    retries: list[Retry] = []
    rows = [row for row, _ in ordered_map(DieOnce(job, plan[1], str(tmp_path / "died")), plan, local_ray,
                                          on_retry=retries.append)]
    assert (tmp_path / "died").exists()
    assert rows == serial["episodes"] and retries == [Retry(index=1, attempts=2)]


def test_dataset_matching_on_ray_equals_serial(local_ray, session_root, tmp_path):
    from kdil_studio.policy.observe import make_extractor
    from kdil_studio.session.session import Session
    from kdil_studio.session.templates import load_templates, template_hashes
    from kdil_studio.matching.dataset import DatasetMatcher

    sess = Session.open("tiny", session_root)
    roles = sess.require_task().role_names
    templates = dict(zip(roles, load_templates(sess.templates_dir, roles)))
    hashes = template_hashes(sess.templates_dir, roles)
    extractor = make_extractor(sess.data["backend"])
    ds = sess.dataset("drawer_seen.zarr")
    items = [(ds, "drawer_seen.zarr", e) for e in range(len(ds))]

    def matcher(cache):
        return DatasetMatcher(templates, hashes, sess.cloud, extractor, method="fine", cache_dir=cache)

    serial = matcher(tmp_path / "serial").match_episodes(items)
    done: list[int] = []
    on_ray = matcher(tmp_path / "ray").match_episodes(items, ray=local_ray, progress=lambda d, t: done.append(d))
    assert done == [1, 2]
    for a, b in zip(serial, on_ray):
        assert (a.episode, a.roles) == (b.episode, b.roles)
        assert np.array_equal(a.positions, b.positions)
        assert [r.status for r in a.results] == [r.status for r in b.results]
    # the driver wrote the same cache entries; a second pass reads them back
    files = sorted(p.relative_to(tmp_path / "serial") for p in (tmp_path / "serial").rglob("*.json"))
    assert len(files) == 2 * len(roles)
    for f in files:
        a, b = (json.loads((tmp_path / side / f).read_text()) for side in ("serial", "ray"))
        assert a["result"].pop("timings_ms").keys() == b["result"].pop("timings_ms").keys()  # wall times differ
        assert a == b
    again = matcher(tmp_path / "ray").match_episodes(items, ray=local_ray)
    assert [fm.positions.tolist() for fm in again] == [fm.positions.tolist() for fm in serial]


def test_the_studios_match_all_on_ray_equals_serial(local_ray, session_root, tmp_path):
    import shutil

    from kdil_studio.session.store import open_or_create
    from kdil_studio.studio.model import Studio

    rows = {}
    for side, spec in (("serial", None), ("ray", local_ray)):
        shutil.copytree(session_root / "tiny", tmp_path / side / "tiny", ignore=shutil.ignore_patterns("matches"))
        studio = Studio(open_or_create("tiny", tmp_path / side), ray=spec)
        done: list[int] = []
        out = studio.match_all("drawer", progress=lambda d, t: done.append(d))
        assert done == [1, 2] and out["count"] == 2
        rows[side] = [(r["dataset"], r["episode"], r["inliers"], r["result"].positions.tolist()) for r in out["rows"]]
        # the cache the driver wrote is what a restarted server's table shows
        again = Studio(open_or_create("tiny", tmp_path / side)).match_all("drawer", cached_only=True)
        assert [r["result"].positions.tolist() for r in again["rows"]] == [r[3] for r in rows[side]]
    assert rows["ray"] == rows["serial"]


def test_data_parallel_losses_equal_single_process(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(TESTS.parent), "OMP_NUM_THREADS": "1"}
    script = str(TESTS / "_ddp_train.py")
    subprocess.run([sys.executable, script, str(tmp_path / "one"), "8"], env=env, check=True, timeout=300,
                   capture_output=True)
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          script, str(tmp_path / "two"), "8"], env=env, timeout=300, capture_output=True, text=True)
    assert ddp.returncode == 0, ddp.stderr[-2000:]

    def losses(run):
        return np.array([json.loads(ln)["loss"] for ln in (run / "metrics.jsonl").read_text().splitlines()])

    one, two = losses(tmp_path / "one"), losses(tmp_path / "two")
    assert len(one) == len(two) == 8  # rank 1 appended nothing
    assert np.ptp(one) > 1e-3  # the losses move: a real comparison
    assert np.abs(one - two).max() < 1e-5, (one, two)
    assert sorted(p.name for p in (tmp_path / "two").rglob("*")) == sorted(p.name for p in (tmp_path / "one").rglob("*"))


@dataclass(frozen=True)
class Refuse:
    """Squares an int; refuses 2 as a user error would be refused."""

    def __call__(self, x: int) -> int:
        from kdil_studio.errors import InputError

        if x == 2:
            raise InputError("item 2 is refused")
        return x * x


def test_task_errors_reach_the_driver_as_themselves(local_ray, tmp_path):
    from kdil_studio.errors import InputError
    from kdil_studio.fanout import FanOutError, _check_reachable

    assert list(ordered_map(Refuse(), [0, 1, 3], local_ray)) == [0, 1, 9]
    got = []
    with pytest.raises(InputError, match="item 2 is refused"):  # not retried: it is deterministic
        got.extend(ordered_map(Refuse(), [0, 1, 2, 3], local_ray))
    assert got == [0, 1]
    with pytest.raises(FanOutError, match="cannot reach Ray at 127.0.0.1:1"):  # not minutes of Ray's retries
        _check_reachable("127.0.0.1:1")
    # a worker that dies on every attempt: a one-line FanOutError once the retries are spent
    with pytest.raises(FanOutError, match=r"item 1: its worker died, 1 attempt\(s\) spent"):
        list(ordered_map(DieOnce(Refuse(), 1, str(tmp_path / "never")), [0, 1], RaySpec(max_retries=0)))


@dataclass(frozen=True)
class SlowMark:
    """Marks each item it begins in ``folder``, refuses item 0 at once, takes 1 s over the others."""

    folder: str

    def __call__(self, x: int) -> int:
        import time

        from kdil_studio.errors import InputError

        Path(self.folder, str(x)).touch()
        if x == 0:
            raise InputError("item 0 is refused")
        time.sleep(1.0)
        return x


def test_an_error_leaves_the_items_not_yet_begun_unrun(local_ray, tmp_path):
    import time

    from kdil_studio.errors import InputError

    with pytest.raises(InputError, match="item 0 is refused"):
        list(ordered_map(SlowMark(str(tmp_path)), list(range(12)), local_ray))
    time.sleep(3.0)  # what was already running finishes; nothing new begins
    begun = sorted(int(p.name) for p in tmp_path.iterdir())
    assert 0 in begun and len(begun) <= 4, begun  # 2 CPUs: item 0 and the few that began beside it
    assert list(ordered_map(Refuse(), [3, 4], local_ray)) == [9, 16]  # the driver and Ray carry on


def test_maps_stopped_early_over_and_over_leave_the_driver_alive(local_ray):
    env = {**os.environ, "PYTHONPATH": str(TESTS.parent)}
    address = ray.get_runtime_context().gcs_address
    done = subprocess.run([sys.executable, str(TESTS / "_ray_stops.py"), address, "30"], env=env, timeout=300,
                          capture_output=True, text=True)
    # the driver's own last word; Ray may print a "(raylet) A worker died ..." notice before it on
    # stdout (its error channel ignores log_to_driver), which says nothing about the driver
    assert done.returncode == 0 and done.stdout.strip().splitlines()[-1:] == ["survived"], done.stderr[-2000:]
