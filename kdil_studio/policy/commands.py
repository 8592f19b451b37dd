"""The ``kdil-studio train`` and ``kdil-studio rollout`` commands as library functions.

``train_session`` picks a session's demonstrations of a task on seen instances, turns
their first frames into keypoints for the observation source (matched once and cached in
``sessions/<name>/matches/``, :mod:`kdil_studio.policy.cache`), then trains
(:func:`kdil_studio.policy.train.train`). The run directory
``sessions/<name>/runs/<run>/`` holds

- ``config.json`` (policy config, steps, seed, mean length; written by ``train``),
- ``run.json`` (session, task, obs source, the episodes trained on, and the keypoints'
  provenance: templates hash and matching version, :func:`observation_provenance`),
- ``normalizer.json`` (the fitted observation / action normalizers, for reading),
- ``checkpoints/latest.pt`` (atomic) and ``metrics.jsonl``.

``rollout_run`` executes a run's policy open loop in fresh simulator worlds
(:func:`kdil_studio.policy.rollout.rollout`): the keypoints come from the first frame
only, by the same :func:`kdil_studio.policy.observe.observe` code path as training; each
episode is recorded for Rerun replay in ``sessions/<name>/rollouts/<run>/``. A run
whose keypoints came from other templates or another matching version than the current
ones is refused (:func:`provenance_change`): its policy would see keypoints unlike those
it was trained on.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.io import atomic_write_json, read_json
from kdil_studio.matching.pipeline import VERSION as MATCHING_VERSION
from kdil_studio.policy.cache import first_frame_keypoints
from kdil_studio.policy.config import OBS_SOURCES, PolicyConfig
from kdil_studio.policy.dataset import PolicyEpisode, from_arrays
from kdil_studio.policy.observe import TEMPLATES_DIR, Observer, observe_env, templates_hash

ProgressFn = Callable[[str, int, int, dict], None]
"""``progress(stage, done, total, info)``: stage "match" (info {}), "train" (info
{"loss"}) or "rollout" (info: the episode's row; {} once before the first episode, when the
run has been checked and loaded)."""


def default_run_name(task: str, obs: str, seed: int) -> str:
    return f"{task}_{obs}_s{seed}"


def rollout_result_path(run_dir: str | Path, instances: str, seed: int) -> Path:
    """Where :func:`rollout_run` writes the result of ``instances`` from ``seed``: ``run_dir/rollouts/<instances>_s<seed>.json``."""
    return Path(run_dir) / "rollouts" / f"{instances}_s{seed}.json"


def observation_provenance(roles: list[str], obs: str, templates_dir: str | Path = TEMPLATES_DIR) -> dict:
    """What an obs source's first-frame keypoints depend on besides the frame:
    ``{"templates_hash", "matching_version"}`` (:func:`kdil_studio.policy.observe.templates_hash`
    of the roles' templates, :data:`kdil_studio.matching.pipeline.VERSION`); both None for
    ``oracle``, which reads the simulator."""
    if obs == "oracle":
        return {"templates_hash": None, "matching_version": None}
    return {"templates_hash": templates_hash(roles, templates_dir), "matching_version": MATCHING_VERSION}


RUN_KEYS = ("task", "obs", "roles")
"""Fields of ``run.json`` that every reader of a run needs."""


def read_run_info(run_dir: str | Path) -> dict:
    """The ``run.json`` of a training run, checked for :data:`RUN_KEYS`.

    Raises:
        NotFoundError: ``run_dir`` holds no ``run.json`` (not a training run).
        FormatError: it is not valid JSON or not an object, lacks a field (named), or names an
            unknown obs source or non-string roles.
    """
    run_json = Path(run_dir) / "run.json"
    if not run_json.is_file():
        raise NotFoundError(f"{run_dir} is not a training run (no run.json)")
    info = read_json(run_json, "run file")
    if not isinstance(info, dict):
        raise FormatError(f"{run_json}: expected a JSON object, got {type(info).__name__}")
    missing = [k for k in RUN_KEYS if k not in info]
    if missing:
        raise FormatError(f"{run_json}: missing {', '.join(missing)}; the run is damaged, train it again")
    if info["obs"] not in OBS_SOURCES:
        raise FormatError(f"{run_json}: obs {info['obs']!r} is not one of {', '.join(OBS_SOURCES)}; train the run again")
    if not isinstance(info["roles"], list) or not all(isinstance(r, str) for r in info["roles"]):
        raise FormatError(f"{run_json}: roles must be a list of names, got {info['roles']!r}; train the run again")
    return info


def provenance_change(info: dict, templates_dir: str | Path = TEMPLATES_DIR) -> str | None:
    """None when a run's ``run.json`` ``info`` records the keypoint provenance that
    ``templates_dir`` and this code give now; else a phrase saying what changed (a run.json
    that records no matching version counts as another version)."""
    now = observation_provenance(info["roles"], info["obs"], templates_dir)
    then = {k: info.get(k) for k in now}
    if then == now:
        return None

    def say(p: dict) -> str:
        version = "unrecorded" if p["matching_version"] is None else f"v{p['matching_version']}"
        return f"templates {str(p['templates_hash'])[:15]}…, matching {version}"

    return f"it was trained on keypoints of {say(then)}, now they come from {say(now)}"


def _session_datasets(session_dir: Path) -> list[Path]:
    paths = sorted(p for p in session_dir.glob("*.zarr") if p.is_dir())
    if not paths:
        raise NotFoundError(f"session {session_dir} holds no *.zarr dataset")
    return paths


def train_session(session: str, task: str, obs: str = "fine", steps: int = 1000, device: str = "cpu",
                  seed: int = 0, resume: bool = False, root: str | Path = Path("sessions"),
                  progress: ProgressFn | None = None, run: str | None = None,
                  config: PolicyConfig | None = None, templates_dir: str | Path = TEMPLATES_DIR,
                  only_successful: bool = True, max_demos: int | None = None) -> Path:
    """Train a policy on a session's ``task`` demonstrations of seen instances; returns the run dir.

    Args:
        session: session name (folder ``root/session``).
        task: "mug", "tool" or "drawer"; episodes whose meta ``task`` equals it and whose
            instance is one of the task's seen instances are used.
        obs: observation source, one of :data:`OBS_SOURCES`.
        steps: total optimizer steps.
        device: "cpu" or "cuda": where the matching pass's feature extractor and the
            training run.
        seed: seeds training (batches, noise, init).
        resume: continue the run from its latest checkpoint (same steps, seed, config).
        run: run name (default ``<task>_<obs>_s<seed>``).
        config: policy config (default ``PolicyConfig()``); ``obs_source`` is set to ``obs``
            and ``yaw_symmetric`` from the task's symmetric roles (reference keypoints
            picked on the first demonstration).
        only_successful: skip demonstrations whose expert failed.
        max_demos: train on the first ``max_demos`` of those demonstrations (datasets in
            name order, episodes in order); default all of them.
    """
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.policy.symmetry import symmetric_groups
    from kdil_studio.policy.train import resolve_device, train
    from kdil_studio.sim.objects.registry import list_instances
    from kdil_studio.sim.tasks import make_task

    if obs not in OBS_SOURCES:
        raise InputError(f"--obs must be one of {', '.join(OBS_SOURCES)}, got {obs!r}")
    if max_demos is not None and max_demos < 1:
        raise InputError(f"--demos must be >= 1, got {max_demos}")
    resolve_device(device)
    session_dir = Path(root) / session
    if not session_dir.is_dir():
        raise NotFoundError(f"no session folder {session_dir}")
    task_def = make_task(task)
    roles = list(task_def.roles)
    seen = set(list_instances(task)["seen"])
    config = (config or PolicyConfig()).replace(obs_source=obs)
    run_dir = session_dir / "runs" / (run or default_run_name(task, obs, seed))

    chosen: list[tuple[Path, object, list[int]]] = []
    for path in _session_datasets(session_dir):
        ds = EpisodeDataset.open(path)
        idx = [i for i in range(len(ds))
               if (m := ds.episode(i).meta).get("task") == task and m.get("instance") in seen
               and (m.get("success", True) or not only_successful)]
        if max_demos is not None:
            idx = idx[:max(0, max_demos - sum(len(i) for _, _, i in chosen))]
        if idx:
            chosen.append((path, ds, idx))
    if not chosen:
        raise NotFoundError(f"session {session} has no {task} demonstrations on seen instances ({', '.join(sorted(seen))})")

    total = sum(len(i) for _, _, i in chosen)
    if max_demos is not None and total < max_demos:
        raise NotFoundError(f"session {session} has {total} {task} demonstrations on seen instances, "
                            f"fewer than the {max_demos} asked for")
    observer = Observer(roles, obs, templates_dir=templates_dir, device=device) if obs != "oracle" else None
    done = 0
    episodes: list[PolicyEpisode] = []
    used = []
    for path, ds, idx in chosen:
        name = path.relative_to(session_dir).as_posix()

        def on_match(k: int, n: int, _base=done) -> None:
            if progress is not None:
                progress("match", min(_base + k, total), total, {})

        kps = first_frame_keypoints(session_dir, _Subset(ds, idx), name, roles, obs,
                                    templates_dir=templates_dir, observer=observer, progress=on_match)
        for j, i in enumerate(idx):
            ep = ds.episode(i)
            episodes.append(from_arrays(kps[j], ep.array("state"), ep.array("action")))
            used.append({"dataset": name, "episode": i})
        done += len(idx)

    keypoint_names = [f"{t.name}/{k.name}" for t in observer.templates for k in t.keypoints] \
        if observer is not None else list(chosen[0][1].episode(chosen[0][2][0]).meta.get("keypoint_names", []))
    keypoint_roles = [r for r, t in zip(roles, observer.templates) for _ in t.keypoints] \
        if observer is not None else [n.split("/", 1)[0] for n in keypoint_names]
    config = config.replace(yaw_symmetric=symmetric_groups(keypoint_roles, task_def.yaw_symmetric,
                                                           episodes[0].keypoints))
    run_info = {"session": session, "task": task, "obs": obs, "roles": roles, "device": device,
                **observation_provenance(roles, obs, templates_dir), "episodes": used}
    run_json = run_dir / "run.json"
    if resume and run_json.exists():
        saved = read_run_info(run_dir)
        if saved.get("episodes") != used or provenance_change(saved, templates_dir) is not None:
            raise InputError(f"cannot resume {run_dir}: the session's demonstrations, the templates or the "
                             f"matching version changed")
    if not resume:
        if (run_dir / "checkpoints" / "latest.pt").exists():
            raise InputError(f"{run_dir} already holds a run; pass --resume or pick another --run")
        atomic_write_json(run_json, run_info)

    def on_step(step: int, loss: float) -> None:
        if progress is not None:
            progress("train", step, steps, {"loss": loss})

    train(episodes, config, steps, seed, run_dir, resume=resume, progress=on_step, keypoint_names=keypoint_names,
          device=device)
    if not run_json.exists():
        atomic_write_json(run_json, run_info)
    _write_normalizer(run_dir)
    return run_dir


class _Subset:
    """The episodes ``idx`` of a dataset, indexed 0..len-1 (what the matches cache iterates)."""

    def __init__(self, ds, idx: list[int]) -> None:
        self._ds, self._idx, self.cameras = ds, idx, ds.cameras

    def __len__(self) -> int:
        return len(self._idx)

    def episode(self, j: int):
        return self._ds.episode(self._idx[j])


def _write_normalizer(run_dir: Path) -> None:
    from kdil_studio.policy.train import read_checkpoint

    model = read_checkpoint(run_dir)["model"]
    norm = {k: v.tolist() for k, v in model.items() if "normalizer" in k}
    atomic_write_json(run_dir / "normalizer.json", norm)


def rollout_run(run_dir: str | Path, episodes: int = 20, instances: str = "seen", seed: int = 0,
                progress: ProgressFn | None = None, device: str = "cpu", time_limit: int | None = None,
                write: bool = True, record: bool = True, record_every: int | None = None,
                templates_dir: str | Path = TEMPLATES_DIR, allow_changed_matching: bool = False,
                runtime: str = "torch", echo: Callable[[str], None] | None = None) -> dict:
    """Evaluate a run open loop in ``episodes`` fresh worlds.

    ``runtime`` executes the action chunks in eager PyTorch (``"torch"``) or as the
    exported graph on ONNX Runtime (``"onnx"``, :mod:`kdil_studio.policy.onnx_chunk`;
    exported once per checkpoint, which ``echo`` announces).

    The keypoints are matched with the templates in ``templates_dir``; unless
    ``allow_changed_matching``, a run trained on keypoints of other templates or another
    matching version is refused (:func:`provenance_change`).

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

    Returns ``{"run", "task", "obs", "instances", "seed", "checkpoint_step", "runtime", "episodes": [rows],
    "summary", "complete"}``; a row is ``{"episode", "instance", "seed", "success", "steps",
    "reason", "replans"}`` (+ ``"rrd"``), the summary ``{"episodes", "successes",
    "success_rate", "mean_steps", "reasons"}`` over the rows so far. When ``write``, written
    to :func:`rollout_result_path` after every episode (``"complete"``
    false) and at the end (true).
    """
    from kdil_studio.policy.diffusion import load_policy
    from kdil_studio.policy.rollout import rollout
    from kdil_studio.sim.generate import episode_plan
    from kdil_studio.sim.world import SimEnv

    run_dir = Path(run_dir)
    info = read_run_info(run_dir)
    task, obs, roles = info["task"], info["obs"], info["roles"]
    if episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {episodes}")
    if time_limit is not None and time_limit < 1:
        raise InputError(f"--time-limit must be >= 1, got {time_limit}")
    change = None if allow_changed_matching else provenance_change(info, templates_dir)
    if change is not None:
        raise InputError(f"{run_dir}: {change}; retrain the run, or pass --allow-changed-matching to execute it anyway")
    policy, pinfo = load_policy(run_dir, runtime=runtime, echo=echo)
    observer = Observer(roles, obs, templates_dir=templates_dir, device=device)
    plan = episode_plan(task, instances, episodes, seed)
    if record:
        from kdil_studio.replay.matches import FrameMatcher
        from kdil_studio.replay.rollout import RolloutRecorder

        session_dir = run_dir.parent.parent
        matcher = FrameMatcher(observer if obs != "oracle"
                               else Observer(roles, "fine", templates_dir=templates_dir, device=device))
    head = {"run": str(run_dir), "task": task, "obs": obs, "instances": instances, "seed": int(seed),
            "checkpoint_step": int(pinfo.get("step", -1)), "runtime": runtime}
    rows = []
    if progress is not None:
        progress("rollout", 0, len(plan), {})
    for i, (instance, ep_seed) in enumerate(plan):
        env = SimEnv(task, instance, seed=ep_seed, render=record or obs != "oracle")
        row = {"episode": i, "instance": instance, "seed": int(ep_seed)}
        try:
            if record:
                rrd = Path("rollouts") / run_dir.name / f"{instances}_s{seed}_ep{i:03d}.rrd"
                text = (f"# rollout {run_dir.name}, episode {i}\n\n- task {task}, instance {instance}, seed {ep_seed}\n"
                        f"- observation {obs}, checkpoint step {head['checkpoint_step']}\n")
                with RolloutRecorder(session_dir / rrd, env, observer, matcher, text, record_every) as recorder:
                    res = rollout(env, policy, recorder.observe, pinfo["mean_length"], seed=ep_seed,
                                  time_limit=time_limit, hooks=recorder)
            else:
                res = rollout(env, policy, lambda e: observe_env(e, observer), pinfo["mean_length"],
                              seed=ep_seed, time_limit=time_limit)
        finally:
            env.close()
        row.update(success=bool(res["success"]), steps=int(res["steps"]), reason=res["reason"],
                   replans=int(res["replans"]))
        if record:
            row["rrd"] = rrd.as_posix()
        rows.append(row)
        out = {**head, "episodes": rows, "summary": _summary(rows), "complete": i + 1 == len(plan)}
        if write:
            atomic_write_json(rollout_result_path(run_dir, instances, seed), out)
        if progress is not None:
            progress("rollout", i + 1, len(plan), row)
    return out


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
