"""The product's surface stage on simulated same-instance scenes (icp_sim.py's protocol, through
kdil_studio.matching.pipeline.match): the FPS template (K = 12) of the seen instance in the
template layout, with and without the surface object_surface records from its segmentation mask,
and with the surface plus views taught by matching it in 4 other layouts (reset seeds 101-104;
selfviews.py's `taught`, as the studio's *Add views by matching*), matched on N more layouts
(reset seeds 1..N), c+f, table in. Prints cm / % under 3 cm.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python surface_sim.py N mug tool drawer
"""
import sys

import numpy as np

from kdil_studio.bench.scenes import render_scene, reset_scene
from kdil_studio.bench.shipped_templates import build_template, template_scene
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.pipeline import match
from kdil_studio.template.surface import object_surface
from selfviews import taught

n = int(sys.argv[1])
ex = get_extractor("kdil-dense")
for category in sys.argv[2:]:
    env, tscene = template_scene(category, ex)
    role = env.roles.index(category)
    built = build_template(env, tscene, role, ex.backend(), kind="fps")
    template, idx = built.template, built.indices
    surfaced = template.with_surface(object_surface(tscene.cloud.points, tscene.object_index == role, template.positions))
    others = []
    for j in range(101, 105):
        reset_scene(env, j)
        others.append(render_scene(env, ex, np.random.default_rng([0, j]), seed=j))
    variants = {"c+f": template, "c+f+surface": surfaced, "+selfviews": taught(surfaced, others)}
    local, body = tscene.body_frame_points()[idx].astype(np.float64), tscene.body[idx]
    err = {k: [] for k in variants}
    for j in range(1, n + 1):
        reset_scene(env, j)
        scene = render_scene(env, ex, np.random.default_rng([0, j]), seed=j)
        T = scene.body_poses[body]
        truth = (np.einsum("nij,nj->ni", T[:, :3, :3], local) + T[:, :3, 3]).astype(np.float32)
        for key, t in variants.items():
            err[key].append(np.linalg.norm(match(t, scene.cloud, method="fine", seed=j).positions - truth, axis=1))
    env.close()
    cells = [f"{k} {100 * np.concatenate(e).mean():.2f}/{100 * np.mean(np.concatenate(e) < 0.03):.0f}" for k, e in err.items()]
    print(f"{category} ({n} layouts, {len(surfaced.surface)} surface points): " + " | ".join(cells), flush=True)
