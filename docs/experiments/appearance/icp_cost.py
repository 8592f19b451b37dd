"""Wall time of icp_hybrid.py's rule (6 ICP candidates, coverage and verification) against c+f, on
15 cached GSO scenes (docs/appearance.md, section 5g).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python icp_cost.py
"""
import time
import numpy as np
from ev import cached_scenes, SEED
from icp_hybrid import scored_candidates, template_surface
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M, render_scene
from kdil_studio.matching.pipeline import match
folder, rendering = "mug_gso_cole_blue", "mujoco/untextured"
template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
spec = next(s for s in scans.SCANS if s.folder == folder)
world = scans.ScanWorld(spec, rendering=rendering)
world.set_pose(*scans.random_pose(spec.kind, np.random.default_rng([SEED, len(spec.folder)])))
scene = render_scene(world, None, np.random.default_rng([SEED, 0]), voxel=VOXEL_M, workspace=scans.SCAN_WORKSPACE, seed=0)
src = template_surface(scene, template.positions)
tc, ti = [], []
for cloud, truth, j, T in items[:15]:
    t0 = time.perf_counter(); f = match(template, cloud, method="fine", seed=j); t1 = time.perf_counter()
    scored_candidates(template, src, cloud, f.transform.matrix().astype(np.float64))
    t2 = time.perf_counter()
    tc.append(t1 - t0); ti.append(t2 - t1)
print(f"{len(src)} surface points, {len(items[0][0])} cloud points; c+f median {1000*np.median(tc):.0f} ms, ICP rule median {1000*np.median(ti):.0f} ms (15 scenes, 2 threads)")
