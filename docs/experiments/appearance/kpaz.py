"""Per FPS keypoint of one scan, the median azimuth offset (degrees about the object frame's z) of its
top-1 and coarse+fine match from the truth (docs/appearance.md, section 5f).

usage: MUJOCO_GL=egl python kpaz.py FOLDER POSES RENDERING
"""
import sys
import numpy as np, torch
from ev import cached_scenes
from kdil_studio.matching.pipeline import match
folder, n, rendering = sys.argv[1], int(sys.argv[2]), sys.argv[3]
template, kp_obj, items, T0 = cached_scenes(folder, rendering, n)
print("keypoints (obj frame: azimuth deg, radius cm, height cm):")
for k, p in enumerate(kp_obj):
    print(k, f"{np.degrees(np.arctan2(p[1], p[0])):+6.1f} {100*np.hypot(p[0], p[1]):5.1f} {100*p[2]:5.1f}")
az = []
for cloud, truth, j, T in items:
    r = match(template, cloud, method="top1", seed=j)
    f = match(template, cloud, method="fine", seed=j)
    row = []
    for pos in (r.positions, f.positions):
        b = (pos - T[:3, 3]) @ T[:3, :3]
        d = np.degrees(np.arctan2(b[:, 1], b[:, 0]) - np.arctan2(kp_obj[:, 1], kp_obj[:, 0]))
        row.append((d + 180) % 360 - 180)
    az.append(row)
az = np.array(az)  # (P, 2, K)
print("median azimuth offset per keypoint, top1 | fine:")
print(" ".join(f"{v:+5.0f}" for v in np.median(az[:, 0], 0)))
print(" ".join(f"{v:+5.0f}" for v in np.median(az[:, 1], 0)))
