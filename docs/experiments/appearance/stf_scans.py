"""Surface, then fine (stf.py) on the 30 scan rows: surface.py's protocol (the one-view FPS template
of pose 0, its surface recorded on pose 0, matched in poses 1-30, ev.py's cached scenes) with c+f,
c+f+surface (the product) and stf. Prints c+f cm / % under 3 cm per row and the rows met.

usage: MUJOCO_GL=egl python stf_scans.py [FOLDER/RENDERING ...]    (default: the 30 rows)
"""
import sys

import numpy as np
from ev import cached_scenes
from stf import match_stf
from surface import ROWS, pose0_surface
from kdil_studio.matching.pipeline import match


def main(rows):
    keys = ("c+f", "c+f+surface", "stf")
    met, means = dict.fromkeys(keys, 0), {k: [] for k in keys}
    for folder, rendering in rows:
        template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
        surfaced = template.with_surface(pose0_surface(folder, rendering, template))
        err = {k: [] for k in keys}
        for cloud, truth, j, T in items:
            for key, r in (("c+f", match(template, cloud, method="fine", seed=j)),
                           ("c+f+surface", match(surfaced, cloud, method="fine", seed=j)),
                           ("stf", match_stf(surfaced, cloud, seed=j))):
                err[key].append(np.linalg.norm(r.positions - truth, axis=1))
        cells = []
        for k, e in err.items():
            e = np.concatenate(e)
            cells.append(f"{k} {100 * e.mean():.2f}/{100 * np.mean(e < 0.03):.0f}")
            met[k] += bool(e.mean() <= 0.015 and np.mean(e < 0.03) >= 0.9)
            means[k].append(e.mean())
        print(f"{folder} {rendering}: " + " | ".join(cells), flush=True)
    print("rows <= 1.5 cm and >= 90 %: " + ", ".join(f"{k} {m} of {len(rows)}" for k, m in met.items()))
    print("mean over rows: " + ", ".join(f"{k} {100 * np.mean(v):.3f} cm" for k, v in means.items()))


if __name__ == "__main__":
    main([tuple(a.split("/", 1)) for a in sys.argv[1:]] or ROWS)
