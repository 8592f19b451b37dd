"""``kdil-studio bench policy``: success of the keypoint policy per observation source ([paper] Tables I, II).

For each task, expert demonstrations of the seen instance (the paper's counts: mug 45,
tool 20, drawer 20) are recorded once into the task's bench session
``<root>/<session>/<task>/`` (the task's preset, the shipped templates; ``<task>_seen.zarr``,
demo seeds 0, 1, ...). On the same demonstrations one policy is trained per observation
source (``oracle``, ``top1``, ``fine`` by default) with
:func:`kdil_studio.policy.train_session.train_session`, then evaluated open loop with
:func:`kdil_studio.sim.rollouts.rollout_run` on the seen instance (20 trials) and
on the unseen instances (10 trials, cycled), from rollout seeds that no demonstration
used. The data-efficiency question (mug, ``fine``, 12 / 24 / 45 demos) trains on the
first N of the same demonstrations.

Everything is resumable: datasets are topped up, a finished run (checkpoint at the full
step count) is reused, a cut one resumes (a run whose keypoints came from another matching
version is refused), and rollout results are read back when they
exist for the same checkpoint. ``inference_ms`` is the median wall time of one DDIM
action chunk (``predict_action``, eager torch) of the first trained policy, timed after
training; :func:`latency` (``kdil-studio bench latency RUN``) times one run alone, eager
and on ONNX Runtime, and reports how busy the host was.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kdil_studio.fanout import RaySpec
from kdil_studio.io import read_json
from kdil_studio.policy.config import OBS_SOURCES, STATE_DIM, PolicyConfig, tiny_config

PAPER_DEMOS = {"mug": 45, "tool": 20, "drawer": 20}
"""Demonstrations of the seen instance per task ([paper] Implementation)."""
PAPER_RESULTS = {
    ("mug", "fine", "seen"): (16, 20), ("tool", "fine", "seen"): (22, 25), ("drawer", "fine", "seen"): (15, 20),
    ("mug", "fine", "unseen"): (6, 10), ("tool", "fine", "unseen"): (7, 10), ("drawer", "fine", "unseen"): (5, 10),
    ("mug", "top1", "seen"): (14, 20), ("tool", "top1", "seen"): (15, 25), ("drawer", "top1", "seen"): (11, 20),
    ("mug", "top1", "unseen"): (7, 10), ("tool", "top1", "unseen"): (2, 10), ("drawer", "top1", "unseen"): (5, 10),
}
"""The paper's Tables I and II: ours (``fine``) and P3-PO (``top1``), (successes, trials)."""
ROLLOUT_SEED = 100_000
"""First rollout seed; demonstrations use seeds 0 .. n-1, so no evaluation world was demonstrated."""


@dataclass
class PolicyBenchConfig:
    """What one ``bench policy`` run trains and evaluates."""

    tasks: tuple[str, ...] = ("mug", "tool", "drawer")
    demos: dict[str, int] = field(default_factory=lambda: dict(PAPER_DEMOS))
    obs: tuple[str, ...] = ("oracle", "top1", "fine")
    seen_trials: int = 20
    unseen_trials: int = 10
    steps: int = 3000
    """Optimizer steps per policy."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    efficiency_demos: tuple[int, ...] = (12, 24, 45)
    """Demo counts of the data-efficiency runs (mug, ``fine``); () skips them."""
    seed: int = 0
    """Training seed of every run."""
    time_limit: int | None = None
    """Max control steps per rollout (default 1.5 x the mean demonstration length)."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["policy"] = self.policy.to_dict()
        return d


def quick_config() -> PolicyBenchConfig:
    """The CI configuration: the mug task, 3 demos, a tiny network, 60 steps, 2 + 1 trials.

    It records, matches, trains and rolls out for real; its success counts say nothing
    about the method (a 60-step policy does not solve the task).
    """
    return PolicyBenchConfig(tasks=("mug",), demos={"mug": 3}, seen_trials=2, unseen_trials=1, steps=60,
                             policy=tiny_config(checkpoint_every=1000), efficiency_demos=(2,), time_limit=40)


def make_config(quick: bool = False, tasks: str | None = None, steps: int | None = None,
                down_dims: str | None = None, seen_trials: int | None = None, unseen_trials: int | None = None,
                efficiency: bool = True, lr: float | None = None, obs: str | None = None,
                augment: bool = True, ema: bool = False, seed: int | None = None) -> PolicyBenchConfig:
    """The full (paper) or quick configuration with the CLI's overrides applied and checked.

    ``tasks`` and ``obs`` are comma-separated ("mug,drawer", "oracle,fine"); ``down_dims``
    too ("64,128", which also sets the step embedding to the first width).
    """
    from kdil_studio.errors import InputError

    cfg = quick_config() if quick else PolicyBenchConfig()
    changes: dict = {}
    if tasks is not None:
        names = tuple(t.strip() for t in tasks.split(",") if t.strip())
        if not names or any(t not in PAPER_DEMOS for t in names):
            raise InputError(f"--tasks must name mug, tool or drawer (comma-separated), got {tasks!r}")
        changes["tasks"] = names
        changes["demos"] = {t: cfg.demos.get(t, min(3, PAPER_DEMOS[t]) if quick else PAPER_DEMOS[t]) for t in names}
    if obs is not None:
        sources = tuple(o.strip() for o in obs.split(",") if o.strip())
        if not sources or any(o not in OBS_SOURCES for o in sources):
            raise InputError(f"--obs must name {', '.join(OBS_SOURCES)} (comma-separated), got {obs!r}")
        changes["obs"] = sources
    if down_dims is not None:
        try:
            dims = tuple(int(d) for d in down_dims.split(","))
        except ValueError:
            raise InputError(f"--down-dims must be comma-separated integers, got {down_dims!r}") from None
        changes["policy"] = cfg.policy.replace(down_dims=dims, step_embed_dim=dims[0])
    if lr is not None:
        if not lr > 0:
            raise InputError(f"--lr must be > 0, got {lr}")
        changes["policy"] = changes.get("policy", cfg.policy).replace(lr=lr)
    for name, value in (("steps", steps), ("seen_trials", seen_trials), ("unseen_trials", unseen_trials)):
        if value is not None:
            if value < 1:
                raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
            changes[name] = value
    if seed is not None:
        if seed < 0:
            raise InputError(f"--seed must be >= 0, got {seed}")
        changes["seed"] = seed
    if not efficiency:
        changes["efficiency_demos"] = ()
    if not augment:
        changes["policy"] = changes.get("policy", cfg.policy).replace(augment=False)
    if ema:
        changes["policy"] = changes.get("policy", cfg.policy).replace(use_ema=True)
    return dataclasses.replace(cfg, **changes)


def ensure_demos(sessions: Path, task: str, n: int, echo: Callable[[str], None]) -> Path:
    """The task's bench session ``sessions/<task>/`` (its preset, the shipped templates) with
    ``<task>_seen.zarr`` holding at least ``n`` demos (seeds 0..); records the missing ones.
    Returns the session folder."""
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.sim.generate import generate
    from kdil_studio.sim.presets import create_preset_session, seed_templates

    sess = create_preset_session(task, task, sessions)
    seed_templates(sess)
    path = sess.folder / f"{task}_seen.zarr"
    have = len(EpisodeDataset.open(path)) if path.exists() else 0
    if have < n:
        echo(f"recording {n - have} {task} demonstrations (seeds {have}..{n - 1}) into {path}")
        generate(task, n - have, "seen", have, path, append=have > 0,
                 on_episode=lambda i, ep: echo(f"  demo {have + i + 1}/{n}: {'ok' if ep.success else 'expert failed'}"))
    return sess.folder


def _checkpoint_step(run_dir: Path, cfg: PolicyBenchConfig | None = None) -> int:
    """Steps done by the run in ``run_dir`` (-1: none); with ``cfg``, refuses a run of another configuration."""
    from kdil_studio.errors import InputError
    from kdil_studio.policy.checkpoint import read_checkpoint

    cfg_path = run_dir / "config.json"
    if not (run_dir / "checkpoints" / "latest.pt").exists() or not cfg_path.exists():
        return -1
    if cfg is not None:
        saved = read_json(cfg_path, "run config")
        data = saved["config"]
        mine = cfg.policy.replace(n_keypoints=data["n_keypoints"], obs_source=data["obs_source"],
                                  yaw_symmetric=data.get("yaw_symmetric", ()))
        if saved["steps"] != cfg.steps or saved["seed"] != cfg.seed or saved["config"] != mine.to_dict():
            raise InputError(f"{run_dir} was trained with another configuration; pass another --session")
    return int(read_checkpoint(run_dir)["step"])


def train_or_reuse(session_dir: Path, task: str, obs: str, n_demos: int, cfg: PolicyBenchConfig,
                   echo: Callable[[str], None]) -> Path:
    """Train run ``<task>_<obs>_d<n>_s<seed>`` (or reuse / resume it); returns its folder."""
    from kdil_studio.errors import InputError
    from kdil_studio.policy.run import matching_change, read_run_info
    from kdil_studio.policy.train_session import train_session

    run = f"{task}_{obs}_d{n_demos}_s{cfg.seed}"
    run_dir = session_dir / "runs" / run
    done = _checkpoint_step(run_dir, cfg)
    change = matching_change(read_run_info(run_dir)) if done >= 0 else None
    if change is not None:
        raise InputError(f"{run_dir}: {change}; pass another --session")
    if done >= cfg.steps:
        echo(f"{run}: trained ({done} steps), reused")
        return run_dir
    echo(f"{run}: training {cfg.steps} steps on {n_demos} demos" + (f" (resuming at {done})" if done >= 0 else ""))
    last = [time.perf_counter()]

    def progress(stage: str, k: int, total: int, info: dict) -> None:
        if stage == "train" and (time.perf_counter() - last[0] > 30 or k == total):
            last[0] = time.perf_counter()
            echo(f"  step {k}/{total} loss {info['loss']:.4f}")

    train_session(session_dir.name, obs=obs, steps=cfg.steps, seed=cfg.seed, resume=done >= 0,
                  root=session_dir.parent, run=run, config=cfg.policy, max_demos=n_demos, progress=progress)
    return run_dir


def training_minutes(run_dir: Path) -> float:
    """Wall minutes the run's optimizer steps took, from ``metrics.jsonl`` (``elapsed_s``
    restarts at every resume, so the last value of each training call is summed)."""
    from kdil_studio.policy.run import read_metrics

    elapsed = [float(m["elapsed_s"]) for m in read_metrics(run_dir / "metrics.jsonl")]
    return sum(e for e, nxt in zip(elapsed, elapsed[1:] + [0.0]) if nxt < e) / 60


def evaluate(run_dir: Path, split: str, trials: int, cfg: PolicyBenchConfig, echo: Callable[[str], None],
             ray: RaySpec | None = None, timing: RolloutTiming | None = None) -> dict:
    """Rollouts of a run on ``split`` (reads back a complete result of the same checkpoint); on Ray
    with ``ray``. Fresh rollouts add their wall time to ``timing``, and with ``timing.compare_serial``
    they are first run serially (writing nothing) for the speed-up."""
    from kdil_studio.sim.rollouts import rollout_result_path, rollout_run

    path = rollout_result_path(run_dir, split, ROLLOUT_SEED)
    step = _checkpoint_step(run_dir)
    if path.exists():
        old = read_json(path, "rollout result")
        if old.get("complete") and old.get("checkpoint_step") == step and old["summary"]["episodes"] == trials:
            return old
    kw = dict(episodes=trials, instances=split, seed=ROLLOUT_SEED, time_limit=cfg.time_limit, record=False, echo=echo)
    serial = rollout_run(run_dir, write=False, **kw) if timing is not None and timing.compare_serial else None
    res = rollout_run(run_dir, ray=ray, **kw,
                      progress=lambda stage, k, n, row: row and echo(f"  {run_dir.name} {split} {k}/{n}: {row['reason']}"))
    if timing is not None:
        timing.add(res, serial)
    s = res["summary"]
    echo(f"{run_dir.name} {split}: {s['successes']}/{s['episodes']}")
    return res


@dataclass
class RolloutTiming:
    """The wall time of a ``bench policy`` call's fresh rollouts (read-back ones excluded)."""

    compare_serial: bool = False
    """Run each fresh rollout set serially first, for the speed-up."""
    wall_s: float = 0.0
    serial_wall_s: float = 0.0
    episodes: int = 0
    equal: bool = True
    """Every serial rollout's rows equal the other run's."""
    ray: dict | None = None
    retries: int = 0

    def add(self, result: dict, serial: dict | None) -> None:
        """Count one :func:`~kdil_studio.sim.rollouts.rollout_run` result (and its serial twin)."""
        self.wall_s += result["wall_s"]
        self.episodes += len(result["episodes"])
        if result["ray"] is not None:
            self.ray = {"address": result["ray"]["address"], "cpus": result["ray"]["cpus"]}
            self.retries += len(result["ray"]["retries"])
        if serial is not None:
            self.serial_wall_s += serial["wall_s"]
            self.equal = self.equal and serial["episodes"] == result["episodes"]

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["speedup"] = self.serial_wall_s / self.wall_s if self.compare_serial and self.wall_s > 0 else None
        return d


def describe_timing(t: dict) -> str:
    """One line of a :meth:`RolloutTiming.to_dict`: wall time, where, speed-up over serial."""
    if not t["episodes"]:
        return "rollouts: all read back from earlier runs (no wall time measured)"
    where = "serial" if t["ray"] is None else f"on Ray ({t['ray']['address'] or 'local'}, {t['ray']['cpus']:g} CPUs)"
    line = f"rollouts: {t['episodes']} episodes in {t['wall_s']:.1f} s {where}"
    if t["retries"]:
        line += f", {t['retries']} retried after their worker died"
    if t["speedup"] is not None:
        line += (f"; serial {t['serial_wall_s']:.1f} s: speed-up {t['speedup']:.2f}x; "
                 f"episodes {'equal' if t['equal'] else 'DIFFERENT'}")
    return line


def _random_observation(policy, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (K, 3) and robot state (STATE_DIM,) float32 drawn from a standard normal for ``policy``."""
    k = policy.config.n_keypoints
    return rng.normal(size=(k, 3)).astype(np.float32), rng.normal(size=STATE_DIM).astype(np.float32)


def chunk_times_ms(policies: dict, repeats: int = 20) -> dict[str, np.ndarray]:
    """(repeats,) wall ms of one DDIM action chunk each (``predict_action``, batch 1) of every
    loaded policy in ``policies`` (name -> policy), on random observations, after 2 untimed
    chunks each. The policies take turns chunk by chunk, so that a change in the host's
    load falls on all of them alike."""
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {name: [] for name in policies}
    for i in range(repeats + 2):
        kp, st = _random_observation(next(iter(policies.values())), rng)
        for name, policy in policies.items():
            start = time.perf_counter()
            policy.predict_action(kp, st, 0.5, seed=i)
            times[name].append(time.perf_counter() - start)
    return {name: np.asarray(t[2:]) * 1000 for name, t in times.items()}


def chunk_gflop(policy) -> float:
    """Floating-point work of one DDIM action chunk of ``policy`` in GFLOP (10^9; a
    multiply-add counts 2), as torch's ``FlopCounterMode`` counts it: the convolutions of
    every denoising step and the FiLM / step-embedding matmuls."""
    from torch.utils.flop_counter import FlopCounterMode

    kp, st = _random_observation(policy, np.random.default_rng(0))
    with FlopCounterMode(display=False) as counter:
        policy.predict_action(kp, st, 0.5)
    return counter.get_total_flops() / 1e9


def inference_ms(run_dir: Path, repeats: int = 20) -> float:
    """Median wall ms of one eager DDIM action chunk of a trained run (:func:`chunk_times_ms`)."""
    from kdil_studio.policy.checkpoint import load_policy

    return float(np.median(chunk_times_ms({"torch": load_policy(run_dir)[0]}, repeats)["torch"]))


LATENCY_GOAL_MS = 30.0
"""Issue goal: median DDIM-20 chunk on CPU."""


def latency(run_dir: Path, repeats: int = 60, threads: int | None = 1, runtimes=("torch", "onnx"),
            echo: Callable[[str], None] | None = None) -> dict:
    """``bench latency``: the chunk latency of one run alone in each of ``runtimes``
    (:data:`kdil_studio.policy.onnx_chunk.RUNTIMES`, timed in turns), with the host's load beside it.

    ``threads`` sets torch's (and ONNX Runtime's) intra-op threads for the measurement
    (restored afterwards; None keeps the default). The 1-minute load average before the
    timed chunks (this process, busy loading, counts for about 1 of it) and the CPU steal
    during them say whether other work shared the cores: with a training beside it on a
    2-core machine the chunk takes 2-3 times as long. ``gflop_per_chunk``
    (:func:`chunk_gflop`) over a runtime's median time gives the rate the host sustained
    (``gflops``), which says how far the chunk is from what the cores can do. With both
    runtimes, ``max_abs_diff`` is the largest difference between their chunks on the same
    inputs (raw action units). ``echo`` announces an ONNX export (once per checkpoint).

    Returns ``{"run", "repeats", "threads", "gflop_per_chunk", "runtimes": {name: {"median_ms",
    "p10_ms", "p90_ms", "gflops", "met"}}, "met", "cpus", "load_avg_1min", "steal_percent",
    "goal_ms"}`` (+ ``"max_abs_diff"``); ``met`` when any runtime meets the goal.
    """
    import os

    from kdil_studio.bench.host import StealMeter, torch_threads
    from kdil_studio.errors import InputError
    from kdil_studio.policy.checkpoint import checkpoint_path, load_policy
    from kdil_studio.policy.onnx_chunk import RUNTIMES, check_runtime, onnx_policy

    if repeats < 1:
        raise InputError(f"--repeats must be >= 1, got {repeats}")
    if threads is not None and threads < 1:
        raise InputError(f"--threads must be >= 1, got {threads}")
    runtimes = tuple(check_runtime(r) for r in runtimes)
    if not runtimes:
        raise InputError(f"--runtime must name some of {', '.join(RUNTIMES)}, got none")
    policy, _ = load_policy(run_dir)
    gflop = chunk_gflop(policy)
    onnx_dir = checkpoint_path(run_dir).parent / "onnx"
    policies = {r: policy if r == "torch" else onnx_policy(policy, onnx_dir, threads, echo) for r in runtimes}
    load = os.getloadavg()[0]
    with torch_threads(threads) as used, StealMeter() as steal:
        ms = chunk_times_ms(policies, repeats)
    rows = {}
    for r, t in ms.items():
        median = float(np.median(t))
        rows[r] = {"median_ms": median, "p10_ms": float(np.percentile(t, 10)), "p90_ms": float(np.percentile(t, 90)),
                   "gflops": gflop / (median / 1000), "met": median <= LATENCY_GOAL_MS}
    result = {"run": str(run_dir), "repeats": int(repeats), "threads": used, "gflop_per_chunk": gflop,
              "runtimes": rows, "met": any(row["met"] for row in rows.values()), "cpus": os.cpu_count(),
              "load_avg_1min": load, "steal_percent": steal.percent, "goal_ms": LATENCY_GOAL_MS}
    if len(policies) == 2:
        kp, st = _random_observation(policy, np.random.default_rng(1))
        a, b = (p.predict_action(kp, st, 0.5, seed=1) for p in policies.values())
        result["max_abs_diff"] = float(np.abs(a - b).max())
    return result


def format_latency(result: dict) -> str:
    """One line per runtime (the chunk latency against the goal), then the work per chunk,
    the agreement of the runtimes and how busy the host was."""
    from kdil_studio.bench.host import describe_steal

    lines = [f"DDIM chunk of {result['run']} over {result['repeats']}, {result['threads']} thread(s):"]
    for name, row in result["runtimes"].items():
        verdict = "met" if row["met"] else "NOT met"
        lines.append(f"  {name:<5} median {row['median_ms']:.1f} ms (p10 {row['p10_ms']:.1f}, "
                     f"p90 {row['p90_ms']:.1f}), {row['gflops']:.1f} GFLOP/s sustained; "
                     f"goal <= {result['goal_ms']:.0f} ms {verdict}")
    agree = (f"; the runtimes' chunks differ by at most {result['max_abs_diff']:.1e}"
             if "max_abs_diff" in result else "")
    lines.append(f"{result['gflop_per_chunk']:.3f} GFLOP per chunk{agree}; load average before the run "
                 f"{result['load_avg_1min']:.2f} on {result['cpus']} CPUs; {describe_steal(result['steal_percent'])}")
    return "\n".join(lines)


def run(cfg: PolicyBenchConfig, root: Path = Path("sessions"), session: str = "bench-policy",
        echo: Callable[[str], None] = print, ray: RaySpec | None = None, compare_serial: bool = False) -> dict:
    """Record, train, evaluate; returns ``{"rows", "efficiency", "train_minutes", "inference_ms", "rollouts", ...}``.

    ``train_minutes`` is the training wall time of every run in the tables, reused ones
    included (:func:`training_minutes`); ``total_minutes`` is this call's wall time. The
    rollouts run on Ray with ``ray`` (one task per episode); ``rollouts``
    (:meth:`RolloutTiming.to_dict`) is their wall time, with ``compare_serial`` beside that of
    the same rollouts run serially first.

    A row is ``{"task", "obs", "split", "successes", "trials", "demos", "run"}``.
    """
    from kdil_studio.errors import InputError
    from kdil_studio.session.task import check_name

    if compare_serial and ray is None:
        raise InputError("--compare-serial compares rollouts on Ray with serial ones; add --ray")
    sessions = Path(root) / check_name(session, "bench session")
    start = time.perf_counter()
    need = {t: max([cfg.demos[t]] + ([max(cfg.efficiency_demos)] if t == "mug" and cfg.efficiency_demos else []))
            for t in cfg.tasks}
    folders = {task: ensure_demos(sessions, task, need[task], echo) for task in cfg.tasks}
    rows, efficiency, minutes, latency = [], [], {}, None
    timing = RolloutTiming(compare_serial=compare_serial)

    def evaluate_run(task: str, obs: str, n: int) -> list[dict]:
        nonlocal latency
        run_dir = train_or_reuse(folders[task], task, obs, n, cfg, echo)
        minutes[run_dir.name] = round(training_minutes(run_dir), 2)
        if latency is None:
            latency = inference_ms(run_dir)
        out = []
        for split, trials in (("seen", cfg.seen_trials), ("unseen", cfg.unseen_trials)):
            s = evaluate(run_dir, split, trials, cfg, echo, ray, timing)["summary"]
            out.append({"task": task, "obs": obs, "split": split, "successes": int(s["successes"]),
                        "trials": int(s["episodes"]), "demos": n, "run": run_dir.name,
                        "reasons": s["reasons"]})
        return out

    for task in cfg.tasks:
        for obs in cfg.obs:
            rows += evaluate_run(task, obs, cfg.demos[task])
    if "mug" in cfg.tasks:
        for n in cfg.efficiency_demos:
            efficiency += evaluate_run("mug", "fine", n)
    return {"rows": rows, "efficiency": efficiency, "train_minutes": round(sum(minutes.values()), 2),
            "train_minutes_per_run": minutes, "inference_ms": latency,
            "total_minutes": round((time.perf_counter() - start) / 60, 2),
            "rollouts": timing.to_dict(), "config": cfg.to_dict()}


def format_tables(result: dict) -> str:
    """Markdown tables shaped like [paper] Tables I (seen) and II (unseen), then data efficiency."""
    rows = result["rows"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    sources = list(dict.fromkeys(r["obs"] for r in rows))
    cell = {(r["task"], r["obs"], r["split"]): r for r in rows}
    lines = []
    for split, title in (("seen", "Table I: seen instance"), ("unseen", "Table II: unseen instances")):
        lines += [f"**{title}** (paper in brackets: ours = fine, P3-PO = top1)", "",
                  "| obs | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
        for obs in sources:
            cells = []
            for task in tasks:
                r = cell.get((task, obs, split))
                text = f"{r['successes']}/{r['trials']}" if r else "–"
                paper = PAPER_RESULTS.get((task, obs, split))
                cells.append(text + (f" ({paper[0]}/{paper[1]})" if paper else ""))
            lines.append(f"| {obs} | " + " | ".join(cells) + " |")
        lines.append("")
    if result["efficiency"]:
        lines += ["**Data efficiency** (mug, fine)", "", "| demos | seen | unseen |", "|---|---|---|"]
        for n in dict.fromkeys(r["demos"] for r in result["efficiency"]):
            got = {r["split"]: r for r in result["efficiency"] if r["demos"] == n}
            lines.append(f"| {n} | " + " | ".join(f"{got[s]['successes']}/{got[s]['trials']}" if s in got else "–"
                                                for s in ("seen", "unseen")) + " |")
        lines.append("")
    lines.append(f"training {result['train_minutes']:.1f} min (all runs in the tables), DDIM action chunk "
                 f"{result['inference_ms']:.0f} ms median, total {result['total_minutes']:.1f} min")
    if "rollouts" in result:
        lines.append(describe_timing(result["rollouts"]))
    return "\n".join(lines)
