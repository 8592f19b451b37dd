"""Coarse, and coarse+fine under other fine-matching parameters (beta, fine_radius), of the FPS template
on nine cached scan rows (docs/appearance.md, section 5g).

usage: MUJOCO_GL=egl python fine_sweep.py
"""

import numpy as np
from ev import cached_scenes
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match

rows = [("mug_gso_cole_blue", r) for r in ("mujoco/textured", "mujoco/untextured", "raycast/flat")] + \
       [("mug_ycb_025", r) for r in ("mujoco/textured", "mujoco/untextured", "raycast/flat")] + \
       [(f, "mujoco/textured") for f in ("tool_ycb_030_fork", "tool_ycb_031_spoon", "tool_ycb_033_spatula")]
variants = {"coarse": None, "b10": MatchParams(), "b30": MatchParams(beta=30.0), "b100": MatchParams(beta=100.0),
            "r1cm": MatchParams(fine_radius=0.01), "r1.5cm": MatchParams(fine_radius=0.015)}
for folder, rendering in rows:
    template, _, items, _ = cached_scenes(folder, rendering, 31)
    cells = []
    for name, p in variants.items():
        e = []
        for cloud, truth, j, T in items:
            r = match(template, cloud, method="coarse" if p is None else "fine", params=p or MatchParams(), seed=j)
            e.append(np.linalg.norm(r.positions - truth, axis=1))
        e = np.concatenate(e) * 100
        cells.append(f"{name} {e.mean():.2f}/{100 * np.mean(e < 3):.0f}")
    print(f"{folder} {rendering}: " + " | ".join(cells), flush=True)
