"""``kdil-studio rollout RUN``: a trained run executed in fresh simulator worlds.

The run's task must name its simulator (``task.simulator``, set by the presets). Its
policy runs open loop (:func:`kdil_studio.policy.rollout.rollout`): the keypoints come from
the first frame only, observed with the run's own templates, cloud and backend
(:func:`kdil_studio.policy.run.run_observer`), the same code path as training; or closed
loop (``rematch_every``): re-matched from the latest frame with a tracking prior
(:meth:`~kdil_studio.policy.observe.Observer.observe`). Each episode is recorded for Rerun
replay in ``sessions/<name>/rollouts/<run>/``.

With ``remote`` (a :class:`RemotePolicy`: the policy server's client,
:class:`kdil_studio.deploy.client.PolicyClient`) the world is driven through the server:
it observes and plans, this process renders and steps the world.
"""

from __future__ import annotations

import functools
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from kdil_studio.errors import InputError, KdilError
from kdil_studio.fanout import RaySpec, Retry, cluster_cpus, ordered_map
from kdil_studio.io import atomic_write_bytes, atomic_write_json
from kdil_studio.policy.observe import Observer
from kdil_studio.policy.run import read_run_info, run_observer
from kdil_studio.session.task import TaskSpec

ProgressFn = Callable[[str, int, int, dict], None]
"""``progress("rollout", done, total, row)``: the episode's row; {} once before the first
episode, when the run has been checked and loaded."""


class RemotePolicy(Protocol):
    """A policy served elsewhere (:class:`kdil_studio.deploy.client.PolicyClient`)."""

    hello: dict
    """What the server said it serves (:mod:`kdil_studio.deploy.protocol`, ``hello``)."""

    def agent(self, env, seed: int, frame_fn: Callable[[object], dict]):
        """A :class:`~kdil_studio.policy.rollout.Agent` of one episode of ``env``, seeded ``seed``,
        sending the frames ``frame_fn(env)`` makes."""


def rollout_result_path(run_dir: str | Path, instances: str, seed: int, rematch_every: int | None = None) -> Path:
    """Where :func:`rollout_run` writes the result of ``instances`` from ``seed``:
    ``run_dir/rollouts/<instances>_s<seed>.json`` (closed loop: ``..._rematch<N>.json``)."""
    tail = "" if rematch_every is None else f"_rematch{rematch_every}"
    return Path(run_dir) / "rollouts" / f"{instances}_s{seed}{tail}.json"


def env_frame(env, rng: np.random.Generator | None = None, render: bool = True) -> dict[str, np.ndarray]:
    """The live frame of a :class:`kdil_studio.sim.world.SimEnv`, as the recorder stores one.

    Depth is made like :func:`kdil_studio.sim.experts.run_expert_episode` does
    (``add_depth_noise`` when ``env.depth_noise``), segmentation from the geom ids.
    ``render=False`` gives only ``keypoints_gt`` and ``state``.
    """
    frame: dict[str, np.ndarray] = {"keypoints_gt": env.keypoints_gt()[0], "state": env.state()}
    if render:
        from kdil_studio.sim.cameras import add_depth_noise

        rng = np.random.default_rng(env.seed + 7919) if rng is None else rng
        for name, view in env.render_views().items():
            frame[f"{name}/rgb"] = view.rgb
            frame[f"{name}/depth"] = add_depth_noise(view.depth_m, rng, enabled=env.depth_noise)
            frame[f"{name}/segmentation"] = env.segmentation(view.geom_id)
    return frame


def observe_env(env, observer: Observer) -> np.ndarray:
    """(K, 3) keypoints of a live env's current frame (the rollout's ``obs_fn``)."""
    return observer(env_frame(env, render=observer.source != "oracle"), env.cameras)


def track_env(env, observer: Observer, previous: np.ndarray) -> np.ndarray:
    """(K, 3) keypoints of a live env's current frame re-matched near ``previous`` (the closed loop's ``track_fn``)."""
    return observer.observe(env_frame(env, render=observer.source != "oracle"), env.cameras, previous).keypoints


def simulator_of(info: dict, run_dir: Path) -> str:
    """The simulated task a run's task is evaluated in; InputError when it has none."""
    task = TaskSpec.from_dict(info["task"])
    if task.simulator is None:
        raise InputError(f"{run_dir}: task {task.name!r} has no simulator to roll out in; its offline evaluation on "
                         "the held-out demonstrations is in checkpoints/eval.json (and the studio's Train tab)")
    return task.simulator


def rollout_run(run_dir: str | Path, episodes: int = 20, instances: str = "seen", seed: int = 0,
                progress: ProgressFn | None = None, device: str = "cpu", time_limit: int | None = None,
                write: bool = True, record: bool = True, record_every: int | None = None,
                allow_changed_matching: bool = False, runtime: str = "torch",
                echo: Callable[[str], None] | None = None, rematch_every: int | None = None,
                remote: RemotePolicy | None = None,
                disturb: Callable[[int], Callable[[int, object], None] | None] | None = None,
                result_name: str | None = None, ray: RaySpec | None = None) -> dict:
    """Evaluate a run in ``episodes`` fresh worlds, open loop or (``rematch_every``) closed loop.

    ``runtime`` executes the action chunks in eager PyTorch (``"torch"``) or as the
    exported graph on ONNX Runtime (``"onnx"``, :mod:`kdil_studio.policy.onnx_chunk`;
    exported once per checkpoint, which ``echo`` announces).

    Episode i resets ``SimEnv(task, instance_i, seed + i)`` (instances cycled from the
    split, or one named instance; cameras rendered when the obs source or the recording
    needs them), observes the first frame with the run's obs source, then runs
    :func:`kdil_studio.policy.rollout.run_episode` (re-plan every ``n_action_steps``; stop on
    success, ``env.failure()`` — e.g. the mug tipped over — or the time limit, 1.5 x the
    mean training length by default).

    With ``record``, episode i is recorded (:class:`kdil_studio.replay.rollout.RolloutRecorder`;
    images at every re-plan, or every ``record_every`` steps) to
    ``<session>/rollouts/<run>/<instances>_s<seed>_ep<i:03d>.rrd``, where ``<session>`` is
    ``run_dir.parent.parent``, and its row gets ``"rrd"``: that path relative to the session.

    ``remote``: the policy server plans (its own ``--rematch-every``; ``rematch_every``,
    ``runtime`` and ``record`` must be left unset, and ``ray`` too); the same seeds give the
    same outcomes. ``disturb(episode seed)`` gives the episode's ``disturb(step, env)`` hook
    (a scripted push, :func:`kdil_studio.policy.rollout.run_episode`) or None.

    With ``ray``, each episode is one Ray task (:func:`kdil_studio.fanout.ordered_map`; a
    worker loads the run once and keeps it for its next episodes); the rows come back in
    episode order and equal the serial ones, since an episode depends only on its seed.
    ``echo`` reports an episode retried because its worker died.

    Returns ``{"run", "task", "obs", "instances", "seed", "checkpoint_step", "runtime",
    "rematch_every", "remote", "episodes": [rows], "summary", "complete", "wall_s", "ray"}``;
    a row is ``{"episode", "instance", "seed", "success", "outcome", "steps", "reason",
    "replans", "observations"}`` (+ ``"rrd"``), the summary ``{"episodes", "successes",
    "success_rate", "mean_steps", "reasons"}`` over the rows so far; ``wall_s`` is the
    episodes' wall time (loading the run excluded), ``ray`` None or ``{"address", "cpus"
    (the cluster's), "retries": [{"episode", "attempts"}]}``. When ``write``, the result is
    written to :func:`rollout_result_path` (or ``run_dir/rollouts/<result_name>.json``)
    after every episode (``"complete"`` false) and at the end (true); the recordings are
    written either way. Only this process writes, atomically.
    """
    from kdil_studio.sim.generate import episode_plan

    run_dir = Path(run_dir)
    if episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {episodes}")
    if time_limit is not None and time_limit < 1:
        raise InputError(f"--time-limit must be >= 1, got {time_limit}")
    if remote is not None and (rematch_every is not None or runtime != "torch" or record or ray is not None):
        raise InputError("with --remote the server observes and plans: --rematch-every and --runtime are the "
                         "server's (serve-policy), the episodes are not recorded (--no-record), and not on Ray")
    if rematch_every is not None and rematch_every < 1:
        raise InputError(f"--rematch-every must be >= 1, got {rematch_every}")
    job = EpisodeJob(str(run_dir), instances, int(seed), device, time_limit, record, record_every,
                     allow_changed_matching, runtime, rematch_every, disturb)
    ctx = load_context(job, echo, remote)
    plan = [(i, instance, int(ep_seed)) for i, (instance, ep_seed) in enumerate(episode_plan(ctx.task, instances,
                                                                                            episodes, seed))]
    head = {"run": str(run_dir), "task": ctx.task, "obs": ctx.obs, "instances": instances, "seed": int(seed),
            "checkpoint_step": ctx.step, "runtime": ctx.runtime, "rematch_every": ctx.rematch_every,
            "remote": remote is not None}
    path = rollout_result_path(run_dir, instances, seed, ctx.rematch_every) if result_name is None else \
        run_dir / "rollouts" / f"{result_name}.json"
    retries: list[dict] = []

    def on_retry(retry: Retry) -> None:
        retries.append({"episode": retry.index, "attempts": retry.attempts})
        if echo is not None:
            echo(f"episode {retry.index}: its worker died; retried, done at attempt {retry.attempts}")

    rows = []
    if progress is not None:
        progress("rollout", 0, len(plan), {})
    fn = job if ray is not None else (lambda item: run_episode(ctx, job, *item))
    cpus = None if ray is None else cluster_cpus(ray)
    start = time.perf_counter()
    for row, rrd in ordered_map(fn, plan, ray=ray, on_retry=on_retry):
        if rrd is not None:
            atomic_write_bytes(run_dir.parent.parent / row["rrd"], rrd)
        rows.append(row)
        out = {**head, "episodes": rows, "summary": _summary(rows), "complete": len(rows) == len(plan),
               "wall_s": round(time.perf_counter() - start, 3),
               "ray": None if ray is None else {"address": ray.address, "cpus": cpus, "retries": retries}}
        if write:
            atomic_write_json(path, out)
        if progress is not None:
            progress("rollout", len(rows), len(plan), row)
    return out


@dataclass(frozen=True)
class EpisodeJob:
    """The settings of one :func:`rollout_run`, picklable: called on ``(episode, instance, seed)``
    in a Ray worker, it loads the run there (once per worker) and runs that episode."""

    run_dir: str
    instances: str
    seed: int
    device: str = "cpu"
    time_limit: int | None = None
    record: bool = True
    record_every: int | None = None
    allow_changed_matching: bool = False
    runtime: str = "torch"
    rematch_every: int | None = None
    """Closed loop: re-match every N control steps (None: open loop)."""
    disturb: Callable[[int], Callable[[int, object], None] | None] | None = None
    """``disturb(episode seed)``: the episode's scripted-push hook, or None."""

    def __call__(self, item: tuple[int, str, int]) -> tuple[dict, bytes | None]:
        from kdil_studio.policy.checkpoint import checkpoint_path

        stamp = checkpoint_path(self.run_dir).stat().st_mtime_ns  # a retrained run is loaded afresh
        return run_episode(_worker_context(self, stamp), self, *item)


@dataclass(frozen=True)
class RolloutContext:
    """A loaded run (or the policy server that serves it): what every episode of a :func:`rollout_run` shares."""

    task: str
    """The simulated task."""
    obs: str
    """The run's observation source."""
    mean_length: float
    """Mean training-episode length (steps): the progress input and the default time limit."""
    n_action_steps: int
    """Steps executed of each chunk."""
    step: int
    """The checkpoint's optimizer step."""
    runtime: str
    rematch_every: int | None
    render: bool
    """Whether episodes render their cameras."""
    observer: Observer | None = None
    """The run's observer (None: ``remote`` observes)."""
    policy: Any = None
    """The loaded :class:`~kdil_studio.policy.rollout.ChunkPolicy` (None: ``remote`` plans)."""
    matcher: Any = None
    """The recording's :class:`~kdil_studio.replay.matches.FrameMatcher`, or None."""
    remote: RemotePolicy | None = None


def load_context(job: EpisodeJob, echo: Callable[[str], None] | None = None,
                 remote: RemotePolicy | None = None) -> RolloutContext:
    """The run of ``job`` checked and loaded (observer, policy, the recording's matcher), or,
    with ``remote``, checked against what the server says it serves."""
    from kdil_studio.policy.checkpoint import load_policy

    run_dir = Path(job.run_dir)
    info = read_run_info(run_dir)
    task = simulator_of(info, run_dir)
    if remote is not None:
        hello = remote.hello
        if hello["task"] != info["task"]["name"] or hello["roles"] != info["roles"]:
            raise InputError(f"the server serves task {hello['task']!r} (roles {hello['roles']}), the run {run_dir} is "
                             f"{info['task']['name']!r} (roles {info['roles']})")
        return RolloutContext(task, info["obs"], hello["mean_length"], hello["n_action_steps"],
                              int(hello["checkpoint_step"]), hello["runtime"], hello["rematch_every"], True,
                              remote=remote)
    observer = run_observer(run_dir, device=job.device, allow_changed_matching=job.allow_changed_matching)
    policy, pinfo = load_policy(run_dir, runtime=job.runtime, echo=echo)
    matcher = _recording_matcher(run_dir, observer, job.device) if job.record else None
    return RolloutContext(task, info["obs"], pinfo["mean_length"], policy.config.n_action_steps,
                          int(pinfo.get("step", -1)), job.runtime, job.rematch_every,
                          job.record or info["obs"] != "oracle", observer, policy, matcher)


@functools.lru_cache(maxsize=2)
def _worker_context(job: EpisodeJob, stamp: int) -> RolloutContext:
    """:func:`load_context` kept per worker process, keyed by the job and its checkpoint's mtime."""
    return load_context(job)


def run_episode(ctx: RolloutContext, job: EpisodeJob, episode: int, instance: str,
                ep_seed: int) -> tuple[dict, bytes | None]:
    """Episode ``episode`` of a :func:`rollout_run`: its row, and its recording's bytes
    (None without ``job.record``), recorded to a temporary file that is then removed."""
    from kdil_studio.policy import rollout as policy_rollout
    from kdil_studio.sim.world import SimEnv

    run_dir = Path(job.run_dir)
    env = SimEnv(ctx.task, instance, seed=ep_seed, render=ctx.render)
    row: dict = {"episode": episode, "instance": instance, "seed": int(ep_seed)}
    push = None if job.disturb is None else job.disturb(ep_seed)
    limit = int(np.ceil(1.5 * ctx.mean_length)) if job.time_limit is None else int(job.time_limit)
    rrd, data = None, None
    try:
        if ctx.remote is not None:
            agent = ctx.remote.agent(env, ep_seed, env_frame)
        else:
            observer = ctx.observer
            agent = policy_rollout.LocalAgent(
                policy_rollout.EpisodePlanner(ctx.policy, ctx.mean_length, ep_seed, ctx.rematch_every),
                lambda e: observe_env(e, observer), lambda e, prev: track_env(e, observer, prev))
        if job.record:
            from kdil_studio.replay.rollout import RolloutRecorder

            rrd = Path("rollouts") / run_dir.name / f"{job.instances}_s{job.seed}_ep{episode:03d}.rrd"
            loop = "open loop" if ctx.rematch_every is None else f"closed loop, re-match every {ctx.rematch_every} steps"
            text = (f"# rollout {run_dir.name}, episode {episode}\n\n- task {ctx.task}, instance {instance}, "
                    f"seed {ep_seed}\n- observation {ctx.obs} ({loop}), checkpoint step {ctx.step}\n")
            with tempfile.TemporaryDirectory(prefix="kdil-rollout-") as tmp:
                path = Path(tmp) / rrd.name  # the recording is named after its file
                with RolloutRecorder(path, env, ctx.observer, ctx.matcher, text, env_frame,
                                     job.record_every) as recorder:
                    agent.obs_fn = recorder.observe
                    res = policy_rollout.run_episode(env, agent, ctx.n_action_steps, limit, hooks=recorder,
                                                     disturb=push)
                data = path.read_bytes()
        else:
            res = policy_rollout.run_episode(env, agent, ctx.n_action_steps, limit, disturb=push)
    finally:
        env.close()
    row.update(success=res.success, outcome=res.outcome.value, steps=int(res.steps), reason=res.reason,
               replans=int(res.replans), observations=int(res.observations))
    if rrd is not None:
        row["rrd"] = rrd.as_posix()
    return row, data


def _recording_matcher(run_dir: Path, observer: Observer, device: str):
    """The :class:`~kdil_studio.replay.matches.FrameMatcher` of a recording: over the policy's own
    observer, or (oracle runs) over fine matching with the run's templates when it kept them."""
    from kdil_studio.replay.matches import FrameMatcher

    if observer.matcher is not None:
        return FrameMatcher(observer.matcher)
    try:
        return FrameMatcher(run_observer(run_dir, device=device, source="fine").matcher)
    except KdilError:
        return None  # an oracle run trained without templates: the recording shows no matches


def _summary(rows: list[dict]) -> dict:
    """``{"episodes", "successes", "success_rate", "mean_steps", "reasons"}`` of rollout rows."""
    reasons: dict[str, int] = {}
    for r in rows:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    n_ok = sum(r["success"] for r in rows)
    return {"episodes": len(rows), "successes": n_ok, "success_rate": n_ok / len(rows),
            "mean_steps": float(np.mean([r["steps"] for r in rows])), "reasons": reasons}


def summary_table(result: dict) -> str:
    """A plain-text table of a :func:`rollout_run` result (per episode, then the summary)."""
    lines = [f"{'ep':>3}  {'instance':<24} {'seed':>6}  {'success':<7} {'steps':>5}  reason"]
    for r in result["episodes"]:
        lines.append(f"{r['episode']:>3}  {r['instance']:<24} {r['seed']:>6}  {'yes' if r['success'] else 'no':<7} "
                     f"{r['steps']:>5}  {r['reason']}")
    s = result["summary"]
    lines.append(f"success {s['successes']}/{s['episodes']} ({100 * s['success_rate']:.0f} %), "
                 f"mean steps {s['mean_steps']:.1f}, reasons " + ", ".join(f"{k} {v}" for k, v in s["reasons"].items()))
    return "\n".join(lines)


def describe_speed(result: dict, serial: dict | None = None) -> str:
    """One line: the episodes' wall time of a :func:`rollout_run` result (on Ray or serial), and
    with ``serial`` (the same episodes run serially, in the same command) the speed-up and
    whether the episodes' rows are equal."""
    where = "serial" if result["ray"] is None else \
        f"on Ray ({result['ray']['address'] or 'local'}, {result['ray']['cpus']:g} CPUs)"
    line = f"{result['summary']['episodes']} episodes in {result['wall_s']:.1f} s {where}"
    retries = [] if result["ray"] is None else result["ray"]["retries"]
    if retries:
        line += f"; {len(retries)} retried after their worker died (episodes {', '.join(str(r['episode']) for r in retries)})"
    if serial is not None:
        same = "equal" if serial["episodes"] == result["episodes"] else "DIFFERENT"
        line += (f"; serial {serial['wall_s']:.1f} s: speed-up {serial['wall_s'] / result['wall_s']:.2f}x; "
                 f"episodes {same}")
    return line
