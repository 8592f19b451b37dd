"""icp_hybrid.py's rule on simulated same-instance scenes, to choose tau away from the scans
(docs/appearance.md, section 5g): the FPS template (K = 12) of the seen instance in layout
TEMPLATE_SEED, matched on N more layouts of the same instance (reset seeds 1..N), table in.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python icp_sim.py N mug tool drawer
"""
import sys

import numpy as np

from icp_hybrid import scored_candidates, template_surface
from kdil_studio.bench.scenes import render_scene, reset_scene
from kdil_studio.bench.shipped_templates import build_template, template_scene
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.pipeline import match

TAUS = (0.5, 1.0, 1.5, 2.0, 3.0)
n = int(sys.argv[1])
ex = get_extractor("kdil-dense")
for category in sys.argv[2:]:
    env, tscene = template_scene(category, ex)
    role = env.roles.index(category)
    built = build_template(env, tscene, role, ex.backend(), kind="fps")
    template, idx = built.template, built.indices
    local, body = tscene.body_frame_points()[idx].astype(np.float64), tscene.body[idx]
    src = template_surface(tscene, template.positions)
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
        pred, g, v = scored_candidates(template, src, cloud, f.transform.matrix().astype(np.float64))
        err = np.linalg.norm(pred - truth[None], axis=2)
        out.setdefault("icp", []).append(err[1])
        for tau in TAUS:
            out.setdefault(f"tau {tau}", []).append(err[int(np.argmax(np.where(v >= v[0] - tau, g, -1)))])
    env.close()
    cells = [f"{k} {100 * np.concatenate(e).mean():.2f}/{100 * np.mean(np.concatenate(e) < 0.03):.0f}" for k, e in out.items()]
    print(f"{category} ({n} layouts): " + " | ".join(cells), flush=True)
