"""Generate expert demonstrations into an episode dataset (``kdil-studio sim generate``)."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.data.episode import Episode
from kdil_studio.errors import InputError
from kdil_studio.sim.cameras import Renderer
from kdil_studio.sim.experts import run_expert_episode
from kdil_studio.sim.objects.registry import get_instance, list_instances
from kdil_studio.sim.world import SimEnv


def resolve_instances(task: str, instances: str) -> list[str]:
    """Instance names for ``instances`` = "seen", "unseen" or one instance name of ``task``."""
    split = list_instances(task)
    if instances in split:
        return split[instances]
    names = split["seen"] + split["unseen"]
    if instances not in names:
        get_instance(instances)  # unknown anywhere: NotFoundError listing the known names
        raise InputError(f"instance {instances!r} does not belong to task {task!r}; choose one of {', '.join(names)}")
    return [instances]


MAX_EPISODES = 100_000
"""Most demonstrations one ``sim generate`` records."""


def episode_plan(task: str, instances: str, episodes: int, seed: int) -> list[tuple[str, int]]:
    """(instance, seed) of each episode: instances cycle, seeds count up from ``seed``."""
    if not 1 <= episodes <= MAX_EPISODES:
        raise InputError(f"--episodes must be in [1, {MAX_EPISODES}], got {str(episodes)[:20]}")
    names = resolve_instances(task, instances)
    return [(names[i % len(names)], seed + i) for i in range(episodes)]


def generate(
    task: str,
    episodes: int,
    instances: str,
    seed: int,
    out: Path,
    depth_noise: bool = True,
    append: bool = False,
    on_episode: Callable[[int, Episode], None] | None = None,
) -> list[dict]:
    """Record ``episodes`` expert demonstrations with both cameras into the zarr store ``out``.

    Each episode is committed to the store as soon as it is recorded, so an interrupted
    run keeps every finished episode. Failed expert episodes are stored too, flagged
    ``success: false`` in their metadata (the experts succeed on ≥ 95 % of seeds).

    Args:
        task: "mug", "tool" or "drawer".
        episodes: number of episodes.
        instances: "seen", "unseen" (cycled) or one instance name.
        seed: seed of the first episode; episode i uses ``seed + i``.
        out: dataset path; must not exist unless ``append``.
        depth_noise: apply the depth noise model.
        append: add to an existing dataset instead of refusing it.
        on_episode: called with (index, episode) after each episode is stored.

    Returns:
        Per episode: ``{"instance", "seed", "success", "steps"}``.
    """
    plan = episode_plan(task, instances, episodes, seed)
    made = [p for p in (Path(out), *Path(out).parents) if not p.exists()]  # what a failed first episode removes
    if append and Path(out).exists():
        dataset = EpisodeDataset.open(out, mode="a")
    else:
        from kdil_studio.sim.cameras import default_cameras

        dataset = EpisodeDataset.create(out, default_cameras())
    summary = []
    try:
        for i, (name, episode_seed) in enumerate(plan):
            episode = run_expert_episode(task, name, seed=episode_seed, render=True, depth_noise=depth_noise)
            dataset.append(episode)
            summary.append({"instance": name, "seed": episode_seed, "success": episode.success,
                            "steps": episode.length})
            if on_episode is not None:
                on_episode(i, episode)
    except BaseException:
        if made and not summary:  # nothing was committed to the dataset this call made: take it back
            shutil.rmtree(made[0], ignore_errors=True)
            for folder in made[1:]:
                try:
                    folder.rmdir()
                except OSError:
                    break
        raise
    return summary


def render_preview(task: str, instance: str | None, seed: int) -> np.ndarray:
    """(480, 2·640, 3) uint8: the front and side camera images of a reset world, side by side."""
    if instance is not None:
        resolve_instances(task, instance)
    env = SimEnv(task, instance, seed=seed, render=False)
    with Renderer(env.model, env.cameras) as renderer:
        views = renderer.render(env.data)
    env.close()
    return np.concatenate([view.rgb for view in views.values()], axis=1)
