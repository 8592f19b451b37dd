"""How much a cheaper cloud changes the keypoints the policy gets (issue 41's latency).

For each task (mug, tool) and seed: a fresh world, the first frame matched with the preset
cloud (the reference observer), the main object pushed 8 cm and turned 30 degrees, then the
pushed frame re-matched with the tracking prior by observers whose cloud differs only in
``pixel_stride`` and ``feature_crop``. Reports per config the median stage times, the error
of its keypoints against the simulator's ground truth of the same named keypoints (median over
a frame's keypoints, then median and 90th percentile over frames), and how far they lie
from the reference observer's on the same frame (median over keypoints and frames).

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python docs/experiments/latency/fast_cloud.py --seeds 20
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

import kdil_studio
from kdil_studio.features.registry import get_extractor
from kdil_studio.policy.observe import Observer
from kdil_studio.sim.presets import CLOUD
from kdil_studio.sim.rollouts import env_frame
from kdil_studio.sim.world import SimEnv

ROLES = {"mug": ["coaster", "mug"], "tool": ["holder", "tool"]}
CONFIGS = [(1, None), (2, None), (1, 32), (2, 32), (2, 64), (3, 32)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tdir = Path(kdil_studio.__file__).parent / "templates"
    extractor = get_extractor("kdil-dense")
    rows = []
    for task, roles in ROLES.items():
        observers = {c: Observer.create(roles, "fine", tdir, dataclasses.replace(CLOUD, pixel_stride=c[0],
                                                                               feature_crop=c[1]), extractor)
                     for c in CONFIGS}
        ref = observers[CONFIGS[0]]
        per = {c: {"dist": [], "error": [], "times": []} for c in CONFIGS}
        for seed in range(args.seeds + 1):
            env = SimEnv(task, seed=seed, render=True)
            try:
                first = ref.observe(env_frame(env), env.cameras).keypoints
                env.move_object(env.task.main_role, [0.08, 0.0], np.radians(30))
                frame, cameras = env_frame(env), env.cameras
                gt = env.keypoints_dict()
            finally:
                env.close()
            base = ref.observe(frame, cameras, first).keypoints
            truth = np.stack([gt[f"{r}/{k.name}"] for r, t in zip(roles, ref.templates) for k in t.keypoints])
            for c, obs in observers.items():
                o = obs.observe(frame, cameras, first)
                if seed == 0:
                    continue  # warm-up
                per[c]["dist"].append(float(np.median(np.linalg.norm(o.keypoints - base, axis=1))))
                per[c]["error"].append(float(np.median(np.linalg.norm(o.keypoints - truth, axis=1))))
                per[c]["times"].append(o.timings_ms)
        for c in CONFIGS:
            d, e, t = np.array(per[c]["dist"]) * 1000, np.array(per[c]["error"]) * 1000, per[c]["times"]
            row = {"task": task, "pixel_stride": c[0], "feature_crop": c[1], "frames": len(d),
                   "error_median_mm": float(np.median(e)), "error_p90_mm": float(np.percentile(e, 90)),
                   "to_reference_median_mm": float(np.median(d)),
                   "median_ms": {k: float(np.median([x[k] for x in t])) for k in t[0]}}
            rows.append(row)
            ms = row["median_ms"]
            print(f"{task:5} stride {c[0]} crop {str(c[1]):>4}: error {row['error_median_mm']:.2f} mm "
                  f"(p90 {row['error_p90_mm']:.2f}), to reference {row['to_reference_median_mm']:.2f} mm; ms: "
                  + ", ".join(f"{k} {v:.1f}" for k, v in ms.items()), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
