"""Geometric refinement of the c+f fit: ICP of the template frame's object surface onto the scene
(docs/appearance.md, section 5g). The surface is pose 0's cloud inside the FPS keypoints' box + 1 cm
without the table ('box'); open3d point-to-plane ICP at 2, 1, 0.5 cm from the coarse transform
('icp'), or from it turned -20..20 deg about the vertical, the start whose result covers the
scene best kept ('ms').

usage: MUJOCO_GL=egl python icp.py FOLDER RENDERING
"""
import sys
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from ev import cached_scenes, SEED
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M, render_scene
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.pipeline import match

folder, rendering = sys.argv[1], sys.argv[2]
template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
spec = next(s for s in scans.SCANS if s.folder == folder)
world = scans.ScanWorld(spec, rendering=rendering)
rng = np.random.default_rng([SEED, len(spec.folder)])
world.set_pose(*scans.random_pose(spec.kind, rng))
scene = render_scene(world, None, np.random.default_rng([SEED, 0]), voxel=VOXEL_M, workspace=scans.SCAN_WORKSPACE, seed=0)
P = scene.cloud.points
kp = template.positions
lo, hi = kp.min(0) - 0.01, kp.max(0) + 0.01
box = np.all((P >= lo) & (P <= hi), 1) & ~scene.table
src = P[box]
print(f"surface: {len(src)} points, {int(((scene.object_index == 0) & box).sum())} of them the scan's")

def pcd(x):
    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x.astype(np.float64)))
    p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.01, max_nn=30))
    return p

def refine(src, cloud, T):
    tgt_pts = cloud.points
    s = (T[:3, :3] @ src.T).T + T[:3, 3]
    lo, hi = s.min(0) - 0.03, s.max(0) + 0.03
    tgt = pcd(tgt_pts[np.all((tgt_pts >= lo) & (tgt_pts <= hi), 1)])
    sp = pcd(src)
    M = T.astype(np.float64)
    for d in (0.02, 0.01, 0.005):
        est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
        r = o3d.pipelines.registration.registration_icp(sp, tgt, d, M, est,
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30))
        M = r.transformation
    return M, r.fitness

def multistart(src, cloud, M0, yaws=(-20, -10, 0, 10, 20)):
    c = (M0[:3, :3] @ src.mean(0)) + M0[:3, 3]
    best = None
    for y in yaws:
        a = np.radians(y)
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        M = M0.astype(np.float64).copy()
        M[:3, :3] = Rz @ M[:3, :3]
        M[:3, 3] = Rz @ (M[:3, 3] - c) + c
        Mr, _ = refine(src, cloud, M)
        s_ = (Mr[:3, :3] @ src.T).T + Mr[:3, 3]
        d = cKDTree(cloud.points).query(s_)[0]
        score = float(np.mean(np.exp(-(d / 0.003) ** 2)))
        if best is None or score > best[1]:
            best = (Mr, score)
    return best[0], best[1]

out = {}
for cloud, truth, j, T in items:
    f = match(template, cloud, method="fine", seed=j)
    out.setdefault("c+f", []).append(np.linalg.norm(f.positions - truth, axis=1))
    M0 = f.transform.matrix()
    for fn, tag in ((refine, "icp"), (multistart, "ms")):
        M, _ = fn(src, cloud, M0)
        pred = (M[:3, :3] @ kp.T).T + M[:3, 3]
        out.setdefault(tag, []).append(np.linalg.norm(pred - truth, axis=1))
    print(f"pose {j}: c+f {100 * out['c+f'][-1].mean():.2f}, icp {100 * out['icp'][-1].mean():.2f}, "
          f"ms {100 * out['ms'][-1].mean():.2f} cm", flush=True)
for k, v in out.items():
    e = np.concatenate(v) * 100
    print(f"{folder} {rendering} {k}: {e.mean():.2f} / {np.mean(e < 3) * 100:.0f} %", flush=True)
