"""The product's surface stage (kdil_studio.matching.surface) on the cached scan rows: the scan
bench's one-view FPS template (pose 0) matched in poses 1-30, c+f without and with the surface
that the studio would record on pose 0 (object_surface: the scan's points in the keypoints' box
+ 1 cm). Prints c+f cm / % under 3 cm and the median time per match of each.

usage: MUJOCO_GL=egl python surface.py [FOLDER/RENDERING ...]    (default: the 30 rows of the scan table)
"""
import sys
import time

import numpy as np
from ev import cached_scenes, SEED
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M, render_scene
from kdil_studio.matching.pipeline import match
from kdil_studio.template.surface import object_surface

RENDERINGS = ("mujoco/textured", "mujoco/untextured", "raycast/flat", "raycast/lambert", "raycast/untextured")
ROWS = [(spec.folder, r) for spec in scans.SCANS for r in RENDERINGS]
"""The scan table's 30 rows (docs/appearance.md section 7: six scans, five renderings)."""


def pose0_surface(folder, rendering, template):
    """The surface object_surface records on the scan bench's pose 0 of ``folder``."""
    spec = next(s for s in scans.SCANS if s.folder == folder)
    world = scans.ScanWorld(spec, rendering=rendering)
    world.set_pose(*scans.random_pose(spec.kind, np.random.default_rng([SEED, len(spec.folder)])))
    scene = render_scene(world, None, np.random.default_rng([SEED, 0]), voxel=VOXEL_M,
                         workspace=scans.SCAN_WORKSPACE, seed=0)
    world.close()
    return object_surface(scene.cloud.points, scene.object_index == 0, template.positions)


def main(rows):
    met = {"c+f": 0, "c+f+surface": 0}
    for folder, rendering in rows:
        template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
        with_surface = template.with_surface(pose0_surface(folder, rendering, template))
        err, ms = {"c+f": [], "c+f+surface": []}, {"c+f": [], "c+f+surface": []}
        for cloud, truth, j, T in items:
            for key, t in (("c+f", template), ("c+f+surface", with_surface)):
                start = time.perf_counter()
                r = match(t, cloud, method="fine", seed=j)
                ms[key].append(1000 * (time.perf_counter() - start))
                err[key].append(np.linalg.norm(r.positions - truth, axis=1))
        cells = [f"{k} {100 * np.concatenate(e).mean():.2f}/{100 * np.mean(np.concatenate(e) < 0.03):.0f} "
                 f"({np.median(ms[k]):.0f} ms)" for k, e in err.items()]
        print(f"{folder} {rendering} ({len(with_surface.surface)} surface points, {len(items)} poses): "
              + " | ".join(cells), flush=True)
        for k, e in err.items():
            e = np.concatenate(e)
            met[k] += bool(e.mean() <= 0.015 and np.mean(e < 0.03) >= 0.9)
    print("rows <= 1.5 cm and >= 90 %: " + ", ".join(f"{k} {m} of {len(rows)}" for k, m in met.items()))


if __name__ == "__main__":
    main([tuple(a.split("/", 1)) for a in sys.argv[1:]] or ROWS)
