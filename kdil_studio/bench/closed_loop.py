"""``kdil-studio bench closed-loop``: open vs closed loop when the object is pushed after the first chunk.

For each task (mug, tool) one policy observing ``fine`` keypoints is rolled out on the seen
instance in four ways, ``trials`` episodes each from the same seeds: open loop (keypoints
from the first frame, [paper] "Execution") and closed loop (re-matched every
``rematch_every`` control steps with the tracking prior, :mod:`kdil_studio.matching.track`),
each without and with a scripted push. The push (:func:`push_object`) happens once, after
the first chunk has been executed: the task's main object (the mug, the tool) is moved
5-10 cm in a random direction and turned up to 45 degrees about the vertical, drawn from
the episode's seed, to a place on the table away from the other object. Rows ``{task,
mode, perturbed, successes, trials, ...}``.

The policies: ``runs`` names trained run folders per task; without one, the ``bench
policy`` run of the task (its session, demonstrations and configuration,
:func:`kdil_studio.bench.policy.train_or_reuse`) is reused or trained. ``--quick`` trains
the policy bench's quick configuration (the mug, 3 demos, a tiny network) and rolls out
2 episodes per row: every mode runs for real, the counts say nothing about the method.

Goal (issue 41): closed loop >= 17/20 under the push where open loop gets <= 6/20, and no
loss without the push.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kdil_studio.fanout import RaySpec

PUSH_SEED = 7_777
"""The push of the episode seeded s draws from ``default_rng(s + PUSH_SEED)``."""
ROLLOUT_SEED = 300_000
"""First episode seed: no demonstration (seeds 0..n-1) and no ``bench policy`` rollout (100000..) used it."""
GOAL = {"closed_pushed": 17, "open_pushed_max": 6, "trials": 20}


@dataclass(frozen=True)
class ClosedLoopConfig:
    """What one ``bench closed-loop`` run evaluates."""

    tasks: tuple[str, ...] = ("mug", "tool")
    trials: int = 20
    """Episodes per (task, mode, perturbed) row."""
    rematch_every: int = 8
    """Closed loop's re-match period in control steps (8: at every re-plan)."""
    push_distance: tuple[float, float] = (0.05, 0.10)
    """Metres the object is moved (uniform)."""
    push_turn_deg: float = 45.0
    """Most degrees it is turned (uniform in +-)."""
    time_limit: int | None = None
    """Max control steps per episode (default 1.5 x the mean demonstration length)."""
    quick: bool = False
    runs: Mapping[str, str] = field(default_factory=dict)
    """Task -> run folder to evaluate (instead of the ``bench policy`` run)."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["runs"] = dict(self.runs)
        return d


def quick_config() -> ClosedLoopConfig:
    """The CI configuration: the mug, 2 episodes per row, 40 control steps."""
    return ClosedLoopConfig(tasks=("mug",), trials=2, time_limit=40, quick=True)


def push_target(env, rng: np.random.Generator, distance: tuple[float, float], turn_deg: float,
                tries: int = 200) -> tuple[np.ndarray, float]:
    """A push of the task's main object: ((2,) shift in metres, turn in radians), drawn with
    ``rng`` so that the object stays on the task's table area (5 cm inside) and 12 cm from
    the other objects; the last draw when none of ``tries`` does."""
    from kdil_studio.sim.tasks import X_RANGE, Y_RANGE

    role = env.task.main_role
    xy = env.body_pose(role)[:2, 3]
    others = [env.body_pose(r)[:2, 3] for r in env.roles if r != role]
    turn = float(rng.uniform(-1, 1) * np.radians(turn_deg))
    for _ in range(tries):
        angle, r = rng.uniform(-np.pi, np.pi), rng.uniform(*distance)
        shift = r * np.array([np.cos(angle), np.sin(angle)])
        to = xy + shift
        inside = X_RANGE[0] + 0.05 <= to[0] <= X_RANGE[1] - 0.05 and Y_RANGE[0] + 0.05 <= to[1] <= Y_RANGE[1] - 0.05
        if inside and all(np.linalg.norm(to - o) >= 0.12 for o in others):
            break
    return shift, turn


def push_once(seed: int, cfg: ClosedLoopConfig) -> Callable[[int, object], None]:
    """The ``disturb(step, env)`` hook of episode ``seed``: pushes at the first re-plan (after the first chunk)."""
    done = [False]

    def disturb(step: int, env) -> None:
        if not done[0]:
            done[0] = True
            shift, turn = push_target(env, np.random.default_rng(seed + PUSH_SEED), cfg.push_distance, cfg.push_turn_deg)
            env.move_object(env.task.main_role, shift, turn)

    return disturb


def policy_run(task: str, cfg: ClosedLoopConfig, root: Path, echo: Callable[[str], None]) -> Path:
    """The run evaluated for ``task``: ``cfg.runs[task]``, or the ``bench policy`` fine run (reused or trained)."""
    from kdil_studio.bench.policy import PolicyBenchConfig, ensure_demos, quick_config as policy_quick, train_or_reuse

    if task in cfg.runs:
        return Path(cfg.runs[task])
    pcfg = policy_quick() if cfg.quick else PolicyBenchConfig()
    session = root / ("bench-policy-quick" if cfg.quick else "bench-policy")
    n = pcfg.demos.get(task, 3)
    return train_or_reuse(ensure_demos(session, task, n, echo), task, "fine", n, pcfg, echo)


def run(cfg: ClosedLoopConfig, root: Path = Path("sessions"), echo: Callable[[str], None] = print,
        ray: RaySpec | None = None) -> dict:
    """Every (task, mode, perturbed) row (module docstring); ``{"config", "rows", "goal"}``.

    With ``ray`` each row's episodes are Ray tasks (:func:`kdil_studio.sim.rollouts.rollout_run`);
    the rows equal the serial ones (an episode and its push depend only on their seeds)."""
    from kdil_studio.sim.rollouts import rollout_run

    rows = []
    for task in cfg.tasks:
        run_dir = policy_run(task, cfg, root, echo)
        for perturbed in (False, True):
            for mode, rematch in (("open", None), ("closed", cfg.rematch_every)):
                name = f"closed-loop_{mode}_{'pushed' if perturbed else 'still'}_s{ROLLOUT_SEED}"
                res = rollout_run(run_dir, episodes=cfg.trials, instances="seen", seed=ROLLOUT_SEED, record=False,
                                  time_limit=cfg.time_limit, rematch_every=rematch, result_name=name,
                                  disturb=(lambda s: push_once(s, cfg)) if perturbed else None, ray=ray,
                                  progress=lambda stage, k, n, row: row and echo(
                                      f"  {task} {mode} {'pushed' if perturbed else 'still'} {k}/{n}: {row['reason']}"))
                s = res["summary"]
                rows.append({"task": task, "mode": mode, "perturbed": perturbed, "successes": s["successes"],
                             "trials": s["episodes"], "reasons": s["reasons"], "mean_steps": s["mean_steps"],
                             "rematch_every": rematch, "run": str(run_dir),
                             "observations": int(sum(r["observations"] for r in res["episodes"]))})
                echo(f"{task} {mode} {'pushed' if perturbed else 'still'}: {s['successes']}/{s['episodes']}")
    return {"config": cfg.to_dict(), "rows": rows, "goal": goal_check(rows)}


def goal_check(rows: list[dict]) -> dict[str, dict]:
    """Per task: whether closed loop reaches 17/20 pushed while open loop gets <= 6/20, and
    closed loop loses nothing without the push (rates, so other trial counts compare too)."""
    out = {}
    for task in dict.fromkeys(r["task"] for r in rows):
        rate = {(r["mode"], r["perturbed"]): r["successes"] / r["trials"] for r in rows if r["task"] == task}
        n = GOAL["trials"]
        out[task] = {"closed_pushed": rate[("closed", True)] >= GOAL["closed_pushed"] / n,
                     "open_pushed_low": rate[("open", True)] <= GOAL["open_pushed_max"] / n,
                     "no_loss_still": rate[("closed", False)] >= rate[("open", False)]}
    return out


def format_table(result: dict) -> str:
    lines = [f"{'task':<6} {'mode':<7} {'pushed':<7} {'success':>9}  reasons"]
    for r in result["rows"]:
        lines.append(f"{r['task']:<6} {r['mode']:<7} {'yes' if r['perturbed'] else 'no':<7} "
                     f"{r['successes']:>4}/{r['trials']:<4}  " + ", ".join(f"{k} {v}" for k, v in r["reasons"].items()))
    for task, g in result["goal"].items():
        lines.append(f"{task}: closed >= 17/20 pushed {'yes' if g['closed_pushed'] else 'no'}; open <= 6/20 pushed "
                     f"{'yes' if g['open_pushed_low'] else 'no'}; no loss without the push "
                     f"{'yes' if g['no_loss_still'] else 'no'}")
    return "\n".join(lines)
