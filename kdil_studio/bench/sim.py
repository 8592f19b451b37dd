"""``kdil-studio bench sim``: episode generation time, physics speed, expert success.

- ``episode_seconds``: wall seconds to record one expert demonstration with both
  cameras (render, depth noise, segmentation) into an episode, median over repeats
  of the seen mug task;
- ``realtime_factor``: simulated seconds per wall second of the expert without
  rendering, per task (median over seeds);
- ``expert``: expert success per task and split over ``n_seeds`` seeds per instance.
"""

from __future__ import annotations

import time

import numpy as np

from kdil_studio.sim.experts import expert_success_rate, run_expert, run_expert_episode
from kdil_studio.sim.objects.registry import TASKS
from kdil_studio.sim.world import CONTROL_HZ, SimEnv


def episode_seconds(task: str, repeats: int) -> list[float]:
    """Wall seconds of ``repeats`` rendered expert episodes of ``task`` (seen instance)."""
    times = []
    for seed in range(repeats):
        start = time.perf_counter()
        run_expert_episode(task, seed=seed, render=True, depth_noise=True)
        times.append(time.perf_counter() - start)
    return times


def realtime_factor(task: str, seeds: int) -> list[float]:
    """Simulated / wall time of the unrendered expert over ``seeds`` seeds."""
    env = SimEnv(task)
    factors = []
    for seed in range(seeds):
        env.reset(seed)
        start = time.perf_counter()
        run_expert(env)
        factors.append(env.t / CONTROL_HZ / (time.perf_counter() - start))
    env.close()
    return factors


def run(n_seeds: int = 50, repeats: int = 3, echo=print) -> dict:
    """All three measurements; ``echo`` reports progress (the expert sweep takes minutes)."""
    echo("timing rendered episodes ...")
    times = episode_seconds("mug", repeats)
    factors = {task: float(np.median(realtime_factor(task, 5))) for task in TASKS}
    expert = []
    for task in TASKS:
        for split in ("seen", "unseen"):
            echo(f"expert {task}/{split}: {n_seeds} seeds per instance ...")
            rate = expert_success_rate(task, split, n_seeds)
            expert.append({k: rate[k] for k in ("task", "split", "successes", "n", "rate", "failures")})
    return {
        "episode_seconds": float(np.median(times)),
        "episode_seconds_all": times,
        "realtime_factor": factors,
        "expert": expert,
    }


def format_table(result: dict) -> str:
    """Markdown tables of :func:`run`'s result."""
    lines = [
        f"rendered mug episode (2 cameras, 640x480): {result['episode_seconds']:.1f} s median",
        "",
        "| task | physics × real time |",
        "|---|---|",
    ]
    lines += [f"| {task} | {factor:.0f}× |" for task, factor in result["realtime_factor"].items()]
    lines += ["", "| task | split | expert successes | rate |", "|---|---|---|---|"]
    lines += [
        f"| {row['task']} | {row['split']} | {row['successes']}/{row['n']} | {row['rate']:.0%} |"
        for row in result["expert"]
    ]
    return "\n".join(lines)
