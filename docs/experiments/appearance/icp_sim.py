"""icp_hybrid.py's rule on simulated same-instance scenes, to choose tau away from the scans
(docs/appearance.md, section 5g): the FPS template (K = 12) of the seen instance in layout
TEMPLATE_SEED, matched on N more layouts of the same instance (reset seeds 1..N), table in.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python icp_sim.py N mug tool drawer
"""
import sys

import numpy as np
import torch
from scipy.spatial import cKDTree

from icp_hybrid import icp, turned
from kdil_studio.bench.scenes import render_scene, reset_scene
from kdil_studio.bench.shipped_templates import build_template, template_scene
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.coarse import verify
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.matching.top1 import cosine_similarity

TAUS = (0.5, 1.0, 1.5, 2.0, 3.0)
n = int(sys.argv[1])
ex = get_extractor("kdil-dense")
for category in sys.argv[2:]:
    env, tscene = template_scene(category, ex)
    role = env.roles.index(category)
    built = build_template(env, tscene, role, ex.backend(), kind="fps")
    template, idx = built.template, built.indices
    local, body = tscene.body_frame_points()[idx].astype(np.float64), tscene.body[idx]
    P = tscene.cloud.points
    kp = template.positions.astype(np.float64)
    lo, hi = kp.min(0) - 0.01, kp.max(0) + 0.01
    src = P[np.all((P >= lo) & (P <= hi), 1) & ~tscene.table].astype(np.float64)
    out = {}
    for j in range(1, n + 1):
        reset_scene(env, j)
        scene = render_scene(env, ex, np.random.default_rng([0, j]), seed=j)
        T = scene.body_poses[body]
        truth = (np.einsum("nij,nj->ni", T[:, :3, :3], local) + T[:, :3, 3]).astype(np.float32)
        cloud = scene.cloud
        f = match(template, cloud, method="fine", seed=j)
        c = match(template, cloud, method="coarse", seed=j)
        out.setdefault("coarse", []).append(np.linalg.norm(c.positions - truth, axis=1))
        out.setdefault("c+f", []).append(np.linalg.norm(f.positions - truth, axis=1))
        if f.transform is None:
            for tau in TAUS:
                out.setdefault(f"tau {tau}", []).append(out["c+f"][-1])
            continue
        M0 = f.transform.matrix().astype(np.float64)
        cen = (M0[:3, :3] @ src.mean(0)) + M0[:3, 3]
        cands = [M0, icp(src, cloud.points, M0)] + [icp(src, cloud.points, turned(M0, cen, d)) for d in (-20, -10, 10, 20)]
        tree = cKDTree(cloud.points)
        g = np.array([np.mean(np.exp(-(tree.query((M[:3, :3] @ src.T).T + M[:3, 3])[0] / 0.003) ** 2)) for M in cands])
        sim = cosine_similarity(torch.from_numpy(template.features), torch.from_numpy(cloud.features))
        pred = np.stack([(M[:3, :3] @ kp.T).T + M[:3, 3] for M in cands]).astype(np.float32)
        v = verify(torch.from_numpy(pred), torch.from_numpy(cloud.points), sim, MatchParams()).numpy()
        err = np.linalg.norm(pred - truth[None], axis=2)
        out.setdefault("icp", []).append(err[1])
        for tau in TAUS:
            out.setdefault(f"tau {tau}", []).append(err[int(np.argmax(np.where(v >= v[0] - tau, g, -1)))])
    env.close()
    cells = [f"{k} {100 * np.concatenate(e).mean():.2f}/{100 * np.mean(np.concatenate(e) < 0.03):.0f}" for k, e in out.items()]
    print(f"{category} ({n} layouts): " + " | ".join(cells), flush=True)
