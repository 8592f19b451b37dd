"""Wall time of icp_hybrid.py's rule (6 ICP candidates, coverage and verification) against c+f, on
15 cached GSO scenes (docs/appearance.md, section 5g).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python icp_cost.py
"""
import time
import numpy as np, torch
from scipy.spatial import cKDTree
from ev import cached_scenes, SEED
from icp_hybrid import icp, turned
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M, render_scene
from kdil_studio.matching.coarse import verify
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.matching.top1 import cosine_similarity
folder, rendering = "mug_gso_cole_blue", "mujoco/untextured"
template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
spec = next(s for s in scans.SCANS if s.folder == folder)
world = scans.ScanWorld(spec, rendering=rendering)
world.set_pose(*scans.random_pose(spec.kind, np.random.default_rng([SEED, len(spec.folder)])))
scene = render_scene(world, None, np.random.default_rng([SEED, 0]), voxel=VOXEL_M, workspace=scans.SCAN_WORKSPACE, seed=0)
P = scene.cloud.points; kp = template.positions.astype(np.float64)
src = P[np.all((P >= kp.min(0) - 0.01) & (P <= kp.max(0) + 0.01), 1) & ~scene.table].astype(np.float64)
tc, ti = [], []
for cloud, truth, j, T in items[:15]:
    t0 = time.perf_counter(); f = match(template, cloud, method="fine", seed=j); t1 = time.perf_counter()
    M0 = f.transform.matrix().astype(np.float64)
    cen = (M0[:3, :3] @ src.mean(0)) + M0[:3, 3]
    cands = [M0, icp(src, cloud.points, M0)] + [icp(src, cloud.points, turned(M0, cen, d)) for d in (-20, -10, 10, 20)]
    tree = cKDTree(cloud.points)
    g = np.array([np.mean(np.exp(-(tree.query((M[:3, :3] @ src.T).T + M[:3, 3])[0] / 0.003) ** 2)) for M in cands])
    sim = cosine_similarity(torch.from_numpy(template.features), torch.from_numpy(cloud.features))
    pred = np.stack([(M[:3, :3] @ kp.T).T + M[:3, 3] for M in cands]).astype(np.float32)
    v = verify(torch.from_numpy(pred), torch.from_numpy(cloud.points), sim, MatchParams()).numpy()
    t2 = time.perf_counter()
    tc.append(t1 - t0); ti.append(t2 - t1)
print(f"{len(src)} surface points, {len(items[0][0])} cloud points; c+f median {1000*np.median(tc):.0f} ms, ICP rule median {1000*np.median(ti):.0f} ms (15 scenes, 2 threads)")
