"""Simulated same-instance layouts, shared by surface_sim.py and stf_sim.py (icp_sim.py's protocol,
through kdil_studio.matching.pipeline.match): the FPS template (K = 12) of the seen instance in the
template layout and the surface object_surface records from its segmentation mask, matched by each
variant on N more layouts (reset seeds 1..N), table in. Prints a line per category, cm / % under 3 cm.
"""
import numpy as np

from kdil_studio.bench.scenes import render_scene, reset_scene
from kdil_studio.bench.shipped_templates import build_template, template_scene
from kdil_studio.features.registry import get_extractor
from kdil_studio.template.surface import object_surface


def run(n, categories, variants):
    """``variants(ex, env, template, surfaced)`` -> {name: fn(cloud, seed) -> MatchResult}, in print order."""
    ex = get_extractor("kdil-dense")
    for category in categories:
        env, tscene = template_scene(category, ex)
        role = env.roles.index(category)
        built = build_template(env, tscene, role, ex.backend(), kind="fps")
        template, idx = built.template, built.indices
        surfaced = template.with_surface(object_surface(tscene.cloud.points, tscene.object_index == role,
                                                        template.positions))
        matchers = variants(ex, env, template, surfaced)
        local, body = tscene.body_frame_points()[idx].astype(np.float64), tscene.body[idx]
        err = {k: [] for k in matchers}
        for j in range(1, n + 1):
            reset_scene(env, j)
            scene = render_scene(env, ex, np.random.default_rng([0, j]), seed=j)
            T = scene.body_poses[body]
            truth = (np.einsum("nij,nj->ni", T[:, :3, :3], local) + T[:, :3, 3]).astype(np.float32)
            for key, fn in matchers.items():
                err[key].append(np.linalg.norm(fn(scene.cloud, j).positions - truth, axis=1))
        env.close()
        cells = [f"{k} {100 * np.concatenate(e).mean():.2f}/{100 * np.mean(np.concatenate(e) < 0.03):.0f}"
                 for k, e in err.items()]
        print(f"{category} ({n} layouts, {len(surfaced.surface)} surface points): " + " | ".join(cells), flush=True)


def fine(template):
    """A variant: ``template`` matched by pipeline.match, method fine."""
    from kdil_studio.matching.pipeline import match

    return lambda cloud, seed: match(template, cloud, method="fine", seed=seed)
