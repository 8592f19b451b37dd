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

from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from kdil_studio.errors import InputError, KdilError
from kdil_studio.io import atomic_write_json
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
                result_name: str | None = None) -> dict:
    """Evaluate a run in ``episodes`` fresh worlds, open loop or (``rematch_every``) closed loop.

    ``runtime`` executes the action chunks in eager PyTorch (``"torch"``) or as the
    exported graph on ONNX Runtime (``"onnx"``, :mod:`kdil_studio.policy.onnx_chunk`;
    exported once per checkpoint, which ``echo`` announces).

    Episode i resets ``SimEnv(task, instance_i, seed + i)`` (instances cycled from the
    split, or one named instance; cameras rendered when the obs source or the recording
    needs them), observes the first frame with the run's obs source, then runs
    :func:`kdil_studio.policy.rollout.rollout` (re-plan every ``n_action_steps``; stop on
    success, ``env.failure()`` — e.g. the mug tipped over — or the time limit, 1.5 x the
    mean training length by default).

    With ``record``, episode i is recorded (:class:`kdil_studio.replay.rollout.RolloutRecorder`;
    images at every re-plan, or every ``record_every`` steps) to
    ``<session>/rollouts/<run>/<instances>_s<seed>_ep<i:03d>.rrd``, where ``<session>`` is
    ``run_dir.parent.parent``, and its row gets ``"rrd"``: that path relative to the session.

    ``remote``: the policy server plans (its own ``--rematch-every``; ``rematch_every``,
    ``runtime`` and ``record`` must be left unset); the same seeds give the same outcomes.
    ``disturb(episode seed)`` gives the episode's ``disturb(step, env)`` hook (a scripted
    push, :func:`kdil_studio.policy.rollout.run_episode`) or None.

    Returns ``{"run", "task", "obs", "instances", "seed", "checkpoint_step", "runtime",
    "rematch_every", "remote", "episodes": [rows], "summary", "complete"}``; a row is
    ``{"episode", "instance", "seed", "success", "outcome", "steps", "reason", "replans",
    "observations"}`` (+ ``"rrd"``), the summary ``{"episodes", "successes",
    "success_rate", "mean_steps", "reasons"}`` over the rows so far. When ``write``, written
    to :func:`rollout_result_path` (or ``run_dir/rollouts/<result_name>.json``) after every
    episode (``"complete"`` false) and at the end (true).
    """
    from kdil_studio.policy.checkpoint import load_policy
    from kdil_studio.policy.rollout import EpisodePlanner, LocalAgent, run_episode
    from kdil_studio.sim.generate import episode_plan
    from kdil_studio.sim.world import SimEnv

    run_dir = Path(run_dir)
    info = read_run_info(run_dir)
    task, obs = simulator_of(info, run_dir), info["obs"]
    if episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {episodes}")
    if time_limit is not None and time_limit < 1:
        raise InputError(f"--time-limit must be >= 1, got {time_limit}")
    if remote is not None and (rematch_every is not None or runtime != "torch" or record):
        raise InputError("with --remote the server observes and plans: --rematch-every and --runtime are the "
                         "server's (serve-policy), and the episodes are not recorded (--no-record)")
    if rematch_every is not None and rematch_every < 1:
        raise InputError(f"--rematch-every must be >= 1, got {rematch_every}")
    plan = episode_plan(task, instances, episodes, seed)
    if remote is None:
        observer = run_observer(run_dir, device=device, allow_changed_matching=allow_changed_matching)
        policy, pinfo = load_policy(run_dir, runtime=runtime, echo=echo)
        mean_length, n_exec, step = pinfo["mean_length"], policy.config.n_action_steps, int(pinfo.get("step", -1))
        render = record or obs != "oracle"
    else:
        hello = remote.hello
        if hello["task"] != info["task"]["name"] or hello["roles"] != info["roles"]:
            raise InputError(f"the server serves task {hello['task']!r} (roles {hello['roles']}), the run {run_dir} is "
                             f"{info['task']['name']!r} (roles {info['roles']})")
        mean_length, n_exec, step = hello["mean_length"], hello["n_action_steps"], int(hello["checkpoint_step"])
        rematch_every, runtime, render = hello["rematch_every"], hello["runtime"], True
    matcher = _recording_matcher(run_dir, observer, device) if record else None
    head = {"run": str(run_dir), "task": task, "obs": obs, "instances": instances, "seed": int(seed),
            "checkpoint_step": step, "runtime": runtime, "rematch_every": rematch_every,
            "remote": remote is not None}
    limit = int(np.ceil(1.5 * mean_length)) if time_limit is None else int(time_limit)
    rows = []
    if progress is not None:
        progress("rollout", 0, len(plan), {})
    for i, (instance, ep_seed) in enumerate(plan):
        env = SimEnv(task, instance, seed=ep_seed, render=render)
        row = {"episode": i, "instance": instance, "seed": int(ep_seed)}
        push = None if disturb is None else disturb(ep_seed)
        try:
            if remote is not None:
                agent = remote.agent(env, ep_seed, env_frame)
            else:
                agent = LocalAgent(EpisodePlanner(policy, mean_length, ep_seed, rematch_every),
                                   lambda e: observe_env(e, observer), lambda e, prev: track_env(e, observer, prev))
            if record:
                from kdil_studio.replay.rollout import RolloutRecorder

                rrd = Path("rollouts") / run_dir.name / f"{instances}_s{seed}_ep{i:03d}.rrd"
                loop = "open loop" if rematch_every is None else f"closed loop, re-match every {rematch_every} steps"
                text = (f"# rollout {run_dir.name}, episode {i}\n\n- task {task}, instance {instance}, seed {ep_seed}\n"
                        f"- observation {obs} ({loop}), checkpoint step {head['checkpoint_step']}\n")
                with RolloutRecorder(run_dir.parent.parent / rrd, env, observer, matcher, text, env_frame,
                                     record_every) as recorder:
                    agent.obs_fn = recorder.observe
                    res = run_episode(env, agent, n_exec, limit, hooks=recorder, disturb=push)
            else:
                res = run_episode(env, agent, n_exec, limit, disturb=push)
        finally:
            env.close()
        row.update(success=res.success, outcome=res.outcome.value, steps=int(res.steps), reason=res.reason,
                   replans=int(res.replans), observations=int(res.observations))
        if record:
            row["rrd"] = rrd.as_posix()
        rows.append(row)
        out = {**head, "episodes": rows, "summary": _summary(rows), "complete": i + 1 == len(plan)}
        if write:
            path = rollout_result_path(run_dir, instances, seed, rematch_every) if result_name is None else \
                run_dir / "rollouts" / f"{result_name}.json"
            atomic_write_json(path, out)
        if progress is not None:
            progress("rollout", i + 1, len(plan), row)
    return out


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
