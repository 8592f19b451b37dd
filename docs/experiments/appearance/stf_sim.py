"""surface_sim.py with a third variant, `stf` (stf.py: the surface aligned, then fine's keypoint
refinement), and with GAMMA arguments `gate GAMMA` variants (stf.gated: fine refines only the
keypoints whose own surface covers the cloud by less than GAMMA). Same layouts and seeds.

The product's surface stage on simulated same-instance scenes (icp_sim.py's protocol, through
kdil_studio.matching.pipeline.match): the FPS template (K = 12) of the seen instance in the
template layout, with and without the surface object_surface records from its segmentation mask,
matched on N more layouts (reset seeds 1..N), c+f, table in. Prints cm / % under 3 cm.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python stf_sim.py N mug tool drawer [--gate GAMMA ...]
"""
import sys

import numpy as np

from kdil_studio.bench.scenes import render_scene, reset_scene
from kdil_studio.bench.shipped_templates import build_template, template_scene
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.pipeline import match
from kdil_studio.template.surface import object_surface
from stf import gated, match_stf

args = sys.argv[1:]
gammas = [float(g) for g in args[args.index("--gate") + 1:]] if "--gate" in args else []
args = args[:args.index("--gate")] if "--gate" in args else args
n = int(args[0])
ex = get_extractor("kdil-dense")
for category in args[1:]:
    env, tscene = template_scene(category, ex)
    role = env.roles.index(category)
    built = build_template(env, tscene, role, ex.backend(), kind="fps")
    template, idx = built.template, built.indices
    surfaced = template.with_surface(object_surface(tscene.cloud.points, tscene.object_index == role, template.positions))
    variants = {"c+f": template, "c+f+surface": surfaced}
    local, body = tscene.body_frame_points()[idx].astype(np.float64), tscene.body[idx]
    err = {k: [] for k in variants}
    for j in range(1, n + 1):
        reset_scene(env, j)
        scene = render_scene(env, ex, np.random.default_rng([0, j]), seed=j)
        T = scene.body_poses[body]
        truth = (np.einsum("nij,nj->ni", T[:, :3, :3], local) + T[:, :3, 3]).astype(np.float32)
        for key, t in variants.items():
            err[key].append(np.linalg.norm(match(t, scene.cloud, method="fine", seed=j).positions - truth, axis=1))
        err.setdefault("stf", []).append(np.linalg.norm(match_stf(surfaced, scene.cloud, seed=j).positions - truth, axis=1))
        for g in gammas:
            r = match_stf(surfaced, scene.cloud, seed=j, fit_fn=gated(g))
            err.setdefault(f"gate {g}", []).append(np.linalg.norm(r.positions - truth, axis=1))
    env.close()
    cells = [f"{k} {100 * np.concatenate(e).mean():.2f}/{100 * np.mean(np.concatenate(e) < 0.03):.0f}" for k, e in err.items()]
    print(f"{category} ({n} layouts, {len(surfaced.surface)} surface points): " + " | ".join(cells), flush=True)
