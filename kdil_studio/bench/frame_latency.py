"""Frame in -> chunk out: what ``bench latency`` times beside the chunk alone (issue 41).

One closed-loop step of a served policy: a new RGB-D frame of every camera (the run's
simulator renders two 640 x 480 cameras) goes through the run's observer (its own cloud config: a
``pixel_stride`` and ``feature_crop`` the session set are timed with it) — features,
lift into the scene cloud, labels, matching with the tracking prior (the task's main
object was pushed 8 cm and turned 30 degrees since the previous frame, whose keypoints are
the prior; the drawer's cabinet is fixed and stays) — then the action chunk. The same frames are also timed through the full fit (no
prior: what the first frame, or a lost track, costs). Rendering is not timed; each
repeat is a fresh world (seed ``i``). Medians in milliseconds per stage.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

STAGES = ("features", "cloud", "labels", "match", "chunk", "total")
"""Keys of a path's ``median_ms``: the observer's stages, the chunk, and frame in -> chunk out."""
GOAL_MS = 100.0
"""Issue 41: frame in -> chunk out median with tracking on this CPU."""


def frame_latency(run_dir: str | Path, repeats: int = 10, runtime: str = "torch", device: str = "cpu",
                  echo: Callable[[str], None] | None = None) -> dict:
    """Median ms per stage of the tracked and the full path (module docstring) with ``runtime``
    chunks, over ``repeats`` worlds of the run's simulator, after one untimed repeat.

    Returns ``{"runtime", "repeats", "cameras": [(name, width, height)], "cloud": {"pixel_stride",
    "feature_crop"}, "pushed", "tracked": {"median_ms":
    {stage: ms}}, "full": {...}, "goal_ms", "met"}`` (``met``: the tracked total within the goal).

    Raises:
        InputError: the run has no simulator, or observes ``oracle`` keypoints (nothing to match).
    """
    from kdil_studio.errors import InputError
    from kdil_studio.policy.checkpoint import load_policy
    from kdil_studio.policy.run import read_run_info, run_observer
    from kdil_studio.sim.rollouts import env_frame, simulator_of
    from kdil_studio.sim.world import SimEnv

    run_dir = Path(run_dir)
    info = read_run_info(run_dir)
    task = simulator_of(info, run_dir)
    if info["obs"] == "oracle":
        raise InputError(f"{run_dir} observes oracle keypoints: no frame is matched; time a matching run's frames")
    if repeats < 1:
        raise InputError(f"--frames must be >= 1, got {repeats}")
    observer = run_observer(run_dir, device=device)
    policy, pinfo = load_policy(run_dir, runtime=runtime, echo=echo)
    times: dict[str, dict[str, list[float]]] = {p: {s: [] for s in STAGES} for p in ("tracked", "full")}
    cameras = []
    for i in range(repeats + 1):
        env = SimEnv(task, seed=i, render=True)
        try:
            first = observer.observe(env_frame(env), env.cameras).keypoints
            main = env.task.main_role
            pushed = env.objects[env.roles.index(main)].free
            if pushed:
                env.move_object(main, [0.08, 0.0], np.radians(30))
            frame, state, cameras = env_frame(env), env.state(), env.cameras
        finally:
            env.close()
        for path, previous in (("tracked", first), ("full", None)):
            start = time.perf_counter()
            obs = observer.observe(frame, cameras, previous)
            clock = time.perf_counter()
            policy.predict_action(obs.keypoints, state, 0.1, seed=i)
            end = time.perf_counter()
            if i == 0:
                continue  # warm-up
            row = times[path]
            for stage in ("features", "cloud", "labels", "match"):
                row[stage].append(obs.timings_ms.get(stage, 0.0))
            row["chunk"].append(1000 * (end - clock))
            row["total"].append(1000 * (end - start))
    cloud = observer.matcher.cloud
    out = {"runtime": runtime, "repeats": repeats, "cameras": [(c.name, c.width, c.height) for c in cameras],
           "cloud": {"pixel_stride": cloud.pixel_stride, "feature_crop": cloud.feature_crop},
           "pushed": bool(pushed), "goal_ms": GOAL_MS}
    for path, row in times.items():
        out[path] = {"median_ms": {s: float(np.median(v)) for s, v in row.items()}}
    out["met"] = out["tracked"]["median_ms"]["total"] <= GOAL_MS
    return out


def format_frame_latency(result: dict) -> str:
    cams = " + ".join(f"{n} {w}x{h}" for n, w, h in result["cameras"])
    cloud = result["cloud"]
    crop = "whole images" if cloud["feature_crop"] is None else f"features within {cloud['feature_crop']} px of the objects"
    lines = [f"frame in -> chunk out ({cams}, pixel stride {cloud['pixel_stride']}, {crop}, {result['runtime']} chunk, "
             f"median of {result['repeats']}):"]
    for path in ("tracked", "full"):
        m = result[path]["median_ms"]
        stages = ", ".join(f"{s} {m[s]:.1f}" for s in STAGES[:-1])
        goal = f"; goal <= {result['goal_ms']:.0f} ms {'met' if result['met'] else 'NOT met'}" if path == "tracked" else ""
        lines.append(f"  {path:<7} total {m['total']:.1f} ms ({stages}){goal}")
    return "\n".join(lines)
