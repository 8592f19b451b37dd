"""Views taught by the matcher, now that fine aligns the template's surface: section 5f's
`multiview2.py` failed because views placed by a feature-driven fit inherit the bias they should
remove. Here the one-view FPS template of pose 0 with its surface (surface.py) is matched in the
scan bench's EXTRA_VIEWS other poses (the `fps+views` poses, not among the matched ones); each
keypoint's feature at the cloud point where it matched (within 1 cm) becomes a view. No ground truth
is used to place them. Then matched on poses 1-30 like the others. Prints c+f cm / % under 3 cm.

usage: MUJOCO_GL=egl python selfviews.py [FOLDER/RENDERING ...]    (default: the 30 rows)
"""
import sys

import numpy as np
from ev import cached_scenes, SEED
from surface import ROWS, pose0_surface
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M, render_scene
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.pipeline import match

EX = get_extractor("kdil-dense")


def extra_scenes(folder, rendering):
    """The EXTRA_VIEWS renders scans.extra_views makes for ``folder`` (same poses and seeds)."""
    spec = next(s for s in scans.SCANS if s.folder == folder)
    world = scans.ScanWorld(spec, rendering=rendering)
    rng = np.random.default_rng([SEED, len(spec.folder), 1])
    out = []
    for i in range(scans.EXTRA_VIEWS):
        world.set_pose(*scans.random_pose(spec.kind, rng))
        out.append(render_scene(world, EX, np.random.default_rng([SEED, 1_000_000 + i]), voxel=VOXEL_M,
                                workspace=scans.SCAN_WORKSPACE, seed=1_000_000 + i))
    world.close()
    return out


def taught(template, scenes):
    """``template`` with a view per keypoint from each scene, where the template matched it."""
    obs = [[] for _ in template.keypoints]
    for i, scene in enumerate(scenes):
        r = match(template, scene.cloud, seed=i)
        for k, idx in enumerate(r.point_index):
            if r.ok and idx >= 0:
                obs[k].append(scene.cloud.features[idx])
    return template.with_views(obs)


def main(rows):
    met = {"c+f+surface": 0, "+selfviews": 0}
    for folder, rendering in rows:
        template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
        surfaced = template.with_surface(pose0_surface(folder, rendering, template))
        variants = {"c+f+surface": surfaced, "+selfviews": taught(surfaced, extra_scenes(folder, rendering))}
        err = {k: [] for k in variants}
        for cloud, truth, j, T in items:
            for k, t in variants.items():
                err[k].append(np.linalg.norm(match(t, cloud, seed=j).positions - truth, axis=1))
        cells = []
        for k, e in err.items():
            e = np.concatenate(e)
            met[k] += bool(e.mean() <= 0.015 and np.mean(e < 0.03) >= 0.9)
            cells.append(f"{k} {100 * e.mean():.2f}/{100 * np.mean(e < 0.03):.0f}")
        print(f"{folder} {rendering}: " + " | ".join(cells), flush=True)
    print("rows <= 1.5 cm and >= 90 %: " + ", ".join(f"{k} {m} of {len(rows)}" for k, m in met.items()))


if __name__ == "__main__":
    main([tuple(a.split("/", 1)) for a in sys.argv[1:]] or ROWS)
