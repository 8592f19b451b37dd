"""``kdil-studio train SESSION``: annotate once, match every demonstration, train.

:func:`train_session` reads the session's task (:class:`~kdil_studio.session.task.TaskSpec`)
and its training and held-out episodes (:class:`~kdil_studio.session.session.Session`),
matches the roles' templates (``<session>/templates/<role>.json``, or ``templates_dir``) on
every episode's first frame through the session's matches cache
(:mod:`kdil_studio.matching.dataset`), and trains the diffusion policy
(:func:`kdil_studio.policy.train.train`) with the offline evaluation on the held-out
episodes. The run folder (:mod:`kdil_studio.policy.run`) gets the task, the templates
(copied, with their sha256), the cloud, the backend, the episodes and their matches.

The matching pass runs on Ray with ``ray`` (one task per episode the cache lacks). Under
``torchrun`` (data-parallel training, :mod:`kdil_studio.policy.distributed`) rank 0 runs it
and writes the run folder; the other ranks then read the matches from the cache.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from kdil_studio.data.verify import require_intact
from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.fanout import RaySpec, Retry
from kdil_studio.io import atomic_write_json
from kdil_studio.matching.dataset import json_safe
from kdil_studio.matching.pipeline import VERSION as MATCHING_VERSION
from kdil_studio.policy.config import OBS_SOURCES, PolicyConfig
from kdil_studio.policy.dataset import PolicyEpisode, from_arrays
from kdil_studio.policy.observe import Observer, make_extractor
from kdil_studio.policy.run import RUN_FORMAT, RUN_VERSION, copy_templates, default_run_name, read_run_info
from kdil_studio.session.session import Session, SessionEpisode
from kdil_studio.session.templates import template_hashes

ProgressFn = Callable[[str, int, int, dict], None]
"""``progress(stage, done, total, info)``: stage "match" (info {}) or "train" (info {"loss"})."""


def plan_training(session: Session, obs: str, max_demos: int | None = None,
                  templates_dir: str | Path | None = None) -> dict:
    """What a run of ``session`` would train on, without training: ``{"task", "roles",
    "templates": {role: {"name", "keypoints", "sha256"}} (for an oracle run only when every role has
    one), "train", "held_out"}`` (the episodes). Refusals are the ones :func:`train_session` gives.

    Raises:
        InputError: no task, an unknown source, or ``max_demos`` < 1.
        NotFoundError: no training episode, or a role without a template (named).
    """
    from kdil_studio.session.templates import load_templates

    if obs not in OBS_SOURCES:
        raise InputError(f"--obs must be one of {', '.join(OBS_SOURCES)}, got {obs!r}")
    if max_demos is not None and max_demos < 1:
        raise InputError(f"--demos must be >= 1, got {max_demos}")
    task = session.require_task()
    roles = task.role_names
    train_eps = session.training_episodes()
    if not train_eps:
        raise NotFoundError(f"session {session.name} has no successful {task.name} demonstrations to train on "
                            f"(datasets: {', '.join(session.dataset_names()) or 'none'}; held out: "
                            f"{len(session.held_out_episodes())})")
    if max_demos is not None:
        if len(train_eps) < max_demos:
            raise NotFoundError(f"session {session.name} has {len(train_eps)} training demonstrations, fewer than "
                                f"the {max_demos} asked for")
        train_eps = train_eps[:max_demos]
    templates = {}
    tdir = Path(templates_dir) if templates_dir is not None else session.templates_dir
    # An oracle run needs no templates; it keeps them when every role has one (its recordings show matches).
    if obs != "oracle" or all((tdir / f"{r}.json").is_file() for r in roles):
        if templates_dir is None and obs != "oracle":
            _check_drafts(session, roles)
        loaded = load_templates(tdir, roles)  # names the first role without a template
        hashes = template_hashes(tdir, roles)
        templates = {r: {"name": t.name, "keypoints": len(t.keypoints), "sha256": hashes[r]}
                     for r, t in zip(roles, loaded)}
    return {"task": task, "roles": roles, "templates": templates, "train": train_eps,
            "held_out": session.held_out_episodes()}


def _check_drafts(session: Session, roles: list[str]) -> None:
    """Refuse a role whose studio draft exists but is too small to be a template (its file is gone)."""
    for role in roles:
        draft = session.data["templates"].get(role)
        if draft is not None and len(draft["keypoints"]) < 3 and not (session.templates_dir / f"{role}.json").is_file():
            raise NotFoundError(f"role {role!r} has no template: its draft in the studio has "
                                f"{len(draft['keypoints'])} keypoints (needs at least 3)")


def train_session(session: str, obs: str = "fine", steps: int = 1000, device: str = "cpu", seed: int = 0,
                  resume: bool = False, root: str | Path = Path("sessions"), progress: ProgressFn | None = None,
                  run: str | None = None, config: PolicyConfig | None = None,
                  templates_dir: str | Path | None = None, max_demos: int | None = None,
                  ray: RaySpec | None = None, echo: Callable[[str], None] | None = None) -> Path:
    """Train a policy on a session's demonstrations; returns the run folder.

    Args:
        session: session name (folder ``root/session``); it must declare its task.
        obs: observation source, one of :data:`OBS_SOURCES`.
        steps: total optimizer steps.
        device: "cpu" or "cuda": where the matching pass's feature extractor and the training run.
        seed: seeds training (batches, noise, init).
        resume: continue the run from its latest checkpoint (same steps, seed, config, episodes, templates).
        run: run name (default ``<task>_<obs>_s<seed>``).
        config: policy config (default ``PolicyConfig()``); ``obs_source`` is set to ``obs``
            and ``yaw_symmetric`` from the task's symmetric roles (reference keypoints
            picked on the templates' own positions; for ``oracle``, on the first demonstration's).
        templates_dir: where ``<role>.json`` live (default the session's ``templates/``).
        max_demos: train on the first ``max_demos`` training episodes (datasets in name
            order, episodes in order); default all of them.
        ray: match on Ray (:func:`kdil_studio.fanout.ordered_map`); None matches here.
        echo: reports an episode whose matching was retried because its Ray worker died.
    """
    from kdil_studio.policy.distributed import start as start_data_parallel
    from kdil_studio.policy.symmetry import symmetric_groups
    from kdil_studio.policy.train import resolve_device, train

    if steps < 1:
        raise InputError(f"--steps must be >= 1, got {steps}")
    dp, _ = start_data_parallel(resolve_device(device))
    main = dp is None or dp.main
    sess = Session.open(session, root)
    plan = plan_training(sess, obs, max_demos, templates_dir)
    for rel in sorted({e.ref.dataset for e in [*plan["train"], *plan["held_out"]]}):
        require_intact(sess.folder / rel)  # a missing or undecodable chunk refuses the run (it would read as zeros)
    task, roles = plan["task"], plan["roles"]
    tdir = Path(templates_dir) if templates_dir is not None else sess.templates_dir
    backend = dict(sess.data["backend"])
    if backend.get("weights") is not None and not Path(backend["weights"]).is_absolute():
        backend["weights"] = str((sess.folder / backend["weights"]).resolve())
    observer = Observer.create(roles, obs, tdir, sess.cloud,
                               None if obs == "oracle" else make_extractor(backend, device=device),
                               cache_dir=sess.folder / "matches")
    config = (config or PolicyConfig()).replace(obs_source=obs)
    run_dir = sess.folder / "runs" / (run or default_run_name(task.name, obs, seed))

    wanted = [*plan["train"], *plan["held_out"]]
    if not main:
        dp.barrier()  # rank 0 matches first; the cache then holds every match
    episodes, matches = _observe(sess, observer, wanted, progress, ray if main else None, echo)
    if dp is not None and main:
        dp.barrier()
    train_eps, held_eps = episodes[:len(plan["train"])], episodes[len(plan["train"]):]
    keypoint_names = _keypoint_names(observer, sess, plan["train"][0])
    keypoint_roles = [n.split("/", 1)[0] for n in keypoint_names] if obs == "oracle" else \
        [r for r, t in zip(roles, observer.templates) for _ in t.keypoints]
    # the templates' positions are the geometry as annotated; a matched observation of a plain disc
    # may put its edge keypoints anywhere on the rim, bunched, so that the centre looks like an edge
    reference = train_eps[0].keypoints if obs == "oracle" else np.concatenate([t.positions for t in observer.templates])
    config = config.replace(yaw_symmetric=symmetric_groups(keypoint_roles, task.yaw_symmetric, reference))
    run_info = {"format": RUN_FORMAT, "version": RUN_VERSION, "session": sess.name, "task": task.to_dict(),
                "obs": obs, "roles": roles, "device": device,
                "templates": {r: t["sha256"] for r, t in plan["templates"].items()},
                "matching_version": None if obs == "oracle" else MATCHING_VERSION,
                "cloud": sess.cloud.to_dict(), "backend": {"name": backend["name"], "weights": backend.get("weights")},
                "episodes": [e.ref.to_dict() for e in plan["train"]],
                "held_out": [e.ref.to_dict() for e in plan["held_out"]]}
    run_json = run_dir / "run.json"
    if resume:
        saved = read_run_info(run_dir)
        if any(saved.get(k) != run_info[k] for k in ("episodes", "templates", "matching_version", "cloud", "task")):
            raise InputError(f"cannot resume {run_dir}: the session's demonstrations, templates, cloud or task, or "
                             "the matching version changed since it started")
    elif main:
        if (run_dir / "checkpoints" / "latest.pt").exists():
            raise InputError(f"{run_dir} already holds a run; pass --resume or pick another --run")
        if plan["templates"]:
            copied = copy_templates(tdir, roles, run_dir)
            if copied != run_info["templates"]:
                raise InputError(f"the templates in {tdir} changed while the run started; start it again")
        atomic_write_json(run_dir / "matches.json", json_safe(matches))
        atomic_write_json(run_json, run_info)

    def on_step(step: int, loss: float) -> None:
        if progress is not None:
            progress("train", step, steps, {"loss": loss})

    train(train_eps, config, steps, seed, run_dir, resume=resume, progress=on_step, keypoint_names=keypoint_names,
          device=device, eval_episodes=held_eps or None)
    if main:
        _write_normalizer(run_dir)
    return run_dir


def _observe(sess: Session, observer: Observer, wanted: list[SessionEpisode], progress: ProgressFn | None,
             ray: RaySpec | None = None, echo: Callable[[str], None] | None = None,
             ) -> tuple[list[PolicyEpisode], dict]:
    """Policy episodes of ``wanted`` (first-frame keypoints + states + actions) and their matches."""
    items = [(sess.dataset(e.ref.dataset), e.ref.dataset, e.ref.episode) for e in wanted]

    def on_retry(retry: Retry) -> None:
        if echo is not None:
            ref = wanted[retry.index].ref
            echo(f"{ref.dataset} episode {ref.episode}: its Ray worker died; matched at attempt {retry.attempts}")

    observed = observer.episodes(items, ray=ray, on_retry=on_retry, progress=None if progress is None else
                                 lambda done, total: progress("match", done, total, {}))
    episodes, rows = [], []
    for (ds, _, _), e, (kp, fm) in zip(items, wanted, observed):
        ep = ds.episode(e.ref.episode)
        if "state" not in ds.keys or "action" not in ds.keys:
            raise InputError(f"{e.ref.dataset} episode {e.ref.episode} records no robot state and action; "
                             "a policy trains on demonstrations with both")
        episodes.append(from_arrays(kp, ep.array("state"), ep.array("action")))
        if fm is not None:
            rows.append({**e.ref.to_dict(), "frame": fm.frame,
                         "results": {r: res.to_dict() for r, res in zip(fm.roles, fm.results)}})
    return episodes, {"source": observer.source, "episodes": rows}


def _keypoint_names(observer: Observer, sess: Session, first: SessionEpisode) -> list[str]:
    """``<template>/<keypoint>`` of every observed keypoint (oracle: the dataset's ``keypoint_names``)."""
    if observer.matcher is not None:
        return [f"{t.name}/{k.name}" for t in observer.templates for k in t.keypoints]
    return list(first.meta.get("keypoint_names", []))


def _write_normalizer(run_dir: Path) -> None:
    from kdil_studio.policy.checkpoint import read_checkpoint

    model = read_checkpoint(run_dir)["model"]
    atomic_write_json(run_dir / "normalizer.json", {k: v.tolist() for k, v in model.items() if "normalizer" in k})

