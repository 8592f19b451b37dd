"""The coarse fit turned about the vertical through its keypoints' centroid to the best dense
verification score (+-30 deg, 2.5 deg steps): does verification know the right yaw? (docs/appearance.md, section 5f)

usage: MUJOCO_GL=egl python polish.py FOLDER POSES RENDERING [VERIFY_RADIUS_M]
"""
import sys
import numpy as np, torch
from ev import cached_scenes
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.matching.top1 import cosine_similarity
from kdil_studio.matching.coarse import verify
folder, n, rendering = sys.argv[1], int(sys.argv[2]), sys.argv[3]
radius = float(sys.argv[4]) if len(sys.argv) > 4 else 0.01
template, _, items, T0 = cached_scenes(folder, rendering, n)
p = MatchParams(); pv = MatchParams(verify_radius=radius)
x = template.positions.astype(np.float64)
offs = np.radians(np.arange(-30, 30.1, 2.5))
e0, e1 = [], []
for cloud, truth, j, T in items:
    pts = torch.from_numpy(cloud.points.astype(np.float32))
    sim = cosine_similarity(torch.from_numpy(template.features.astype(np.float32)), torch.from_numpy(cloud.features.astype(np.float32)), cloud_unit=cloud.unit_features)
    r = match(template, cloud, method="coarse", params=p, seed=j)
    y = r.positions.astype(np.float64); c = y.mean(0)
    preds = []
    for a in offs:
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        preds.append((y - c) @ Rz.T + c)
    v = verify(torch.from_numpy(np.array(preds, dtype=np.float32)), pts, sim, pv).numpy()
    best = preds[int(v.argmax())]
    e0.append(np.linalg.norm(y - truth, axis=1).mean()); e1.append(np.linalg.norm(best - truth, axis=1).mean())
print(f"coarse {100*np.mean(e0):.2f} cm -> verify-polished yaw {100*np.mean(e1):.2f} cm")
