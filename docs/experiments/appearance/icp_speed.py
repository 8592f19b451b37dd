"""Can the surface stage be made cheaper? Its ICP with looser convergence (relative fitness / rmse
1e-4 or 1e-3 instead of open3d's 1e-6) or in two rounds (1.5 and 0.5 cm) instead of three, on 12
cached poses of four scan rows: median ms per match (c+f), mean error cm, and the largest keypoint
move against the product's settings. docs/appearance.md, section 5h.

usage: MUJOCO_GL=egl python icp_speed.py
"""
import time

import numpy as np
import open3d as o3d
from ev import cached_scenes
from surface import pose0_surface
from kdil_studio.matching import surface as S
from kdil_studio.matching.pipeline import match

reg = o3d.pipelines.registration


def make_icp(rel, iters, dists):
    """surface._icp with convergence ``rel``, at most ``iters`` iterations a round, rounds at ``dists`` metres."""
    def icp(source, target, start):
        est = reg.TransformationEstimationPointToPlane()
        crit = reg.ICPConvergenceCriteria(relative_fitness=rel, relative_rmse=rel, max_iteration=iters)
        t = start
        for d in dists:
            t = reg.registration_icp(source, target, d, t, est, crit).transformation
        return np.asarray(t)
    return icp


orig = S._icp
variants = {"now": orig, "rel1e-4": make_icp(1e-4, 30, (0.02, 0.01, 0.005)), "rel1e-3": make_icp(1e-3, 30, (0.02, 0.01, 0.005)),
            "2rounds": make_icp(1e-6, 30, (0.015, 0.005))}
for folder, rendering in [("mug_gso_cole_blue", "mujoco/untextured"), ("mug_ycb_025", "raycast/flat"), ("drawer_libero_wooden_cabinet", "mujoco/textured"), ("tool_ycb_033_spatula", "raycast/lambert")]:
    template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
    t = template.with_surface(pose0_surface(folder, rendering, template))
    res, ms, err = ({k: [] for k in variants} for _ in range(3))
    for cloud, truth, j, T in items[:12]:
        for k, fn in variants.items():
            S._icp = fn
            s = time.perf_counter(); r = match(t, cloud, seed=j); ms[k].append(time.perf_counter() - s)
            res[k].append(r.positions); err[k].append(np.linalg.norm(r.positions - truth, axis=1).mean())
    S._icp = orig
    print(folder, rendering, " | ".join(f"{k} {1000*np.median(ms[k]):.0f} ms err {100*np.mean(err[k]):.3f} maxdiff {1000*max(np.abs(a-b).max() for a,b in zip(res[k],res['now'])):.2f} mm" for k in variants), flush=True)
