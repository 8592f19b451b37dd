"""The true pose of each scan pose turned -40..+40 deg about the vertical through the object: the
summed dense verification score and soft inlier count of the FPS template at each turn, and the
turn each prefers per pose (docs/appearance.md, section 5f).

usage: MUJOCO_GL=egl python yawsweep.py FOLDER POSES RENDERING
"""
import sys, json
import numpy as np, torch
from ev import cached_scenes
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.matching.top1 import cosine_similarity, rank
from kdil_studio.matching.coarse import verify, find_candidates, _Reach, _pair, _weights
folder, n, rendering = sys.argv[1], int(sys.argv[2]), sys.argv[3]
template, _, items, T0 = cached_scenes(folder, rendering, n)
p = MatchParams()
x = template.positions.astype(np.float64)
offs = np.arange(-40, 41, 5)
tot_v = np.zeros(len(offs)); tot_s = np.zeros(len(offs))
for cloud, truth, j, T in items:
    rel = T @ np.linalg.inv(T0)
    pts = torch.from_numpy(cloud.points.astype(np.float32))
    sim = cosine_similarity(torch.from_numpy(template.features.astype(np.float32)), torch.from_numpy(cloud.features.astype(np.float32)), cloud_unit=cloud.unit_features)
    cand = find_candidates(rank(sim, p.candidate_pool), pts, p)
    reach = _Reach.of(cand)
    c = T[:3, 3]
    preds = []
    for d in offs:
        a = np.radians(d); Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        y = (x @ rel[:3, :3].T + rel[:3, 3] - c) @ Rz.T + c
        preds.append(y)
    pr = torch.from_numpy(np.array(preds, dtype=np.float32))
    v = verify(pr, pts, sim, p).numpy()
    inl, gap, slot = _pair(pr, reach, cand, p.inlier_threshold, p.beta)
    s = _weights(gap, inl, slot, cand, p).sum(1).numpy()
    tot_v += v; tot_s += s
    r = match(template, cloud, method="coarse", params=p, seed=j)
    dr = r.transform.rotation.astype(np.float64) @ rel[:3, :3].T
    yaw = np.degrees(np.arctan2(dr[1, 0], dr[0, 0]))
    print(f"pose {j:2d} fit yaw off {yaw:+5.1f}  verify argmax {offs[v.argmax()]:+3d}  support argmax {offs[s.argmax()]:+3d}   v@0 {v[8]:.2f} vmax {v.max():.2f}")
print("sum verify:", " ".join(f"{o:+d}:{t:.1f}" for o, t in zip(offs, tot_v)))
print("sum support:", " ".join(f"{o:+d}:{t:.1f}" for o, t in zip(offs, tot_s)))
