"""ICP candidates of the coarse fit, chosen by geometry and the dense feature verification together
(docs/appearance.md, section 5g): the coarse transform, ICP from it (icp.py's surface and schedule) and
ICP from it turned -20, -10, 10, 20 deg; `geo|v>=v0-tau` keeps the candidate whose surface covers the
scene best among those whose verification score is within tau of the coarse fit's.

The table is left out of the surface by the ground truth (`gt`, default) or, as a user's frame
would need, without it: `plane` removes the dominant plane of the box's points, `scene-plane` the
box's points within 4 mm of the whole frame's dominant plane (the table), both by open3d
segment_plane at 4 mm.

usage: MUJOCO_GL=egl python icp_hybrid.py [gt|plane|scene-plane]    (the nine cached scan rows)
"""
import sys

import numpy as np, torch
import open3d as o3d
from scipy.spatial import cKDTree
from ev import cached_scenes, SEED
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M, render_scene
from kdil_studio.matching.coarse import verify
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.matching.top1 import cosine_similarity


def pcd(x):
    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x.astype(np.float64)))
    p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.01, max_nn=30))
    return p

def icp(src, tgt_pts, M):
    s = (M[:3, :3] @ src.T).T + M[:3, 3]
    lo, hi = s.min(0) - 0.03, s.max(0) + 0.03
    tgt = pcd(tgt_pts[np.all((tgt_pts >= lo) & (tgt_pts <= hi), 1)])
    sp = pcd(src)
    for d in (0.02, 0.01, 0.005):
        M = o3d.pipelines.registration.registration_icp(sp, tgt, d, M, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)).transformation
    return M

def turned(M0, c, deg):
    a = np.radians(deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    M = M0.copy(); M[:3, :3] = Rz @ M[:3, :3]; M[:3, 3] = Rz @ (M[:3, 3] - c) + c
    return M


def dominant_plane(points):
    """(a, b, c, d) of the (N, 3) points' dominant plane, unit normal (open3d RANSAC, 4 mm, seeded)."""
    o3d.utility.random.seed(0)
    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    plane, _ = p.segment_plane(distance_threshold=0.004, ransac_n=3, num_iterations=500)
    return np.asarray(plane) / np.linalg.norm(plane[:3])


def off_plane(points, plane):
    """The (N, 3) points farther than 4 mm from ``plane``."""
    return points[np.abs(points @ plane[:3] + plane[3]) > 0.004]


def template_surface(scene, positions, table="gt"):
    """(M, 3) float64 points of ``scene``'s cloud inside the box of the (K, 3) template ``positions``
    grown 1 cm, the table left out as ``table`` says (see the module docstring)."""
    P = scene.cloud.points
    inside = np.all((P >= positions.min(0) - 0.01) & (P <= positions.max(0) + 0.01), 1)
    if table == "gt":
        src = P[inside & ~scene.table]
    else:
        src = off_plane(P[inside], dominant_plane(P[inside] if table == "plane" else P))
    return src.astype(np.float64)


def scored_candidates(template, src, cloud, M0):
    """The candidates of the rule for coarse transform (4, 4) ``M0``: M0, ICP from it, ICP from it
    turned -20, -10, 10, 20 deg. Returns their (C, K, 3) keypoints, (C,) coverage of the scene by
    the surface ``src`` and (C,) dense verification scores."""
    kp = template.positions.astype(np.float64)
    cen = (M0[:3, :3] @ src.mean(0)) + M0[:3, 3]
    cands = [M0, icp(src, cloud.points, M0)] + [icp(src, cloud.points, turned(M0, cen, d)) for d in (-20, -10, 10, 20)]
    tree = cKDTree(cloud.points)
    g = np.array([np.mean(np.exp(-(tree.query((M[:3, :3] @ src.T).T + M[:3, 3])[0] / 0.003) ** 2)) for M in cands])
    sim = cosine_similarity(torch.from_numpy(template.features), torch.from_numpy(cloud.features))
    pred = np.stack([(M[:3, :3] @ kp.T).T + M[:3, 3] for M in cands]).astype(np.float32)
    v = verify(torch.from_numpy(pred), torch.from_numpy(cloud.points), sim, MatchParams()).numpy()
    return pred, g, v


def main(table="gt"):
    rows = [("mug_gso_cole_blue", r) for r in ("mujoco/textured", "mujoco/untextured", "raycast/flat")] + \
           [("mug_ycb_025", r) for r in ("mujoco/textured", "mujoco/untextured", "raycast/flat")] + \
           [(f, "mujoco/textured") for f in ("tool_ycb_030_fork", "tool_ycb_031_spoon", "tool_ycb_033_spatula")]
    for folder, rendering in rows:
        template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
        spec = next(s for s in scans.SCANS if s.folder == folder)
        world = scans.ScanWorld(spec, rendering=rendering)
        world.set_pose(*scans.random_pose(spec.kind, np.random.default_rng([SEED, len(spec.folder)])))
        scene = render_scene(world, None, np.random.default_rng([SEED, 0]), voxel=VOXEL_M, workspace=scans.SCAN_WORKSPACE, seed=0)
        world.close()
        src = template_surface(scene, template.positions, table)
        out = {}
        for cloud, truth, j, T in items:
            f = match(template, cloud, method="fine", seed=j)
            c = match(template, cloud, method="coarse", seed=j)
            pred, g, v = scored_candidates(template, src, cloud, f.transform.matrix().astype(np.float64))
            err = np.linalg.norm(pred - truth[None], axis=2)  # (C, K)
            out.setdefault("coarse", []).append(np.linalg.norm(c.positions - truth, axis=1))
            out.setdefault("c+f", []).append(np.linalg.norm(f.positions - truth, axis=1))
            out.setdefault("icp", []).append(err[1])
            for tau in (0.5, 1.0, 2.0):
                ok = v >= v[0] - tau
                out.setdefault(f"geo|v>=v0-{tau}", []).append(err[int(np.argmax(np.where(ok, g, -1)))])
            out.setdefault("g*v", []).append(err[int(np.argmax(g * v))])
            out.setdefault("icp-if-both-up", []).append(err[1] if (g[1] > g[0] and v[1] >= v[0] - 0.5) else err[0])
        cells = [f"{k} {100 * np.concatenate(e).mean():.2f}/{100 * np.mean(np.concatenate(e) < 0.03):.0f}" for k, e in out.items()]
        print(f"{folder} {rendering} ({table}, {len(src)} surface points): " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:2])
