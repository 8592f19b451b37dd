"""How far the coarse fit is turned, per pose, on one scan's FPS template (docs/appearance.md, section 5f).

For each matched pose: the angle between the coarse transform's rotation and the true one
(pose j times pose 0 inverted; the template is made on pose 0), its signed part about the
table normal, the scale, the centroid's offset, and the mean keypoint error of coarse and
coarse+fine; then what the errors would be with the true transform (the template's own
noise floor), and the fine error against the yaw error.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python rotation.py FOLDER POSES RENDERING ['{"part_rounds": 0}']
"""
import json
import sys

import numpy as np

from ev import cached_scenes
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match


def angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def main(folder: str, n: int, rendering: str, overrides: dict) -> None:
    template, _, items, T0 = cached_scenes(folder, rendering, n)
    params = MatchParams(**overrides)
    x = template.positions.astype(np.float64)
    rows = []
    for cloud, truth, j, T in items:
        rel = T @ np.linalg.inv(T0)
        floor = np.linalg.norm(x @ rel[:3, :3].T + rel[:3, 3] - truth, axis=1)
        c = match(template, cloud, method="coarse", params=params, seed=j)
        f = match(template, cloud, method="fine", params=params, seed=j)
        if c.transform is None:
            print(f"pose {j:2d}: no transform")
            continue
        dr = c.transform.rotation.astype(np.float64) @ rel[:3, :3].T
        yaw = float(np.degrees(np.arctan2(dr[1, 0], dr[0, 0])))
        true_yaw = float(np.degrees(np.arctan2(rel[1, 0], rel[0, 0])))
        centre = c.transform.scale * c.transform.rotation @ x.mean(0) + c.transform.translation
        rows.append((j, angle_deg(dr), yaw, c.transform.scale, 100 * np.linalg.norm(centre - (rel[:3, :3] @ x.mean(0) + rel[:3, 3])),
                     100 * np.linalg.norm(c.positions - truth, axis=1).mean(), 100 * np.linalg.norm(f.positions - truth, axis=1).mean(),
                     100 * floor.mean(), int(c.inliers.sum())))
        r = rows[-1]
        print(f"pose {j:2d}: turned {true_yaw:+6.1f}°, fit off {r[1]:5.1f}° (yaw {r[2]:+5.1f}°) scale {r[3]:.3f} centre {r[4]:.2f} cm  "
              f"coarse {r[5]:.2f}  c+f {r[6]:.2f}  true-transform {r[7]:.2f} cm  inliers {r[8]}", flush=True)
    a = np.array([r[1:] for r in rows])
    print(f"median rot {np.median(a[:, 0]):.1f}°, mean |yaw| {np.abs(a[:, 1]).mean():.1f}°, poses > 5° {int((a[:, 0] > 5).sum())}/{len(a)}, "
          f"> 10° {int((a[:, 0] > 10).sum())}; mean coarse {a[:, 4].mean():.2f} c+f {a[:, 5].mean():.2f} "
          f"true-transform {a[:, 6].mean():.2f} cm; corr(|yaw|, c+f) {np.corrcoef(np.abs(a[:, 1]), a[:, 5])[0, 1]:.2f}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4]) if len(sys.argv) > 4 else {})
