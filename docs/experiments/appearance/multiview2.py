"""As multiview.py, but the other poses' points located by matching the template itself (coarse or
fine, all keypoints or only inliers), one or two rounds: self-taught views (docs/appearance.md, section 5f).

usage: MUJOCO_GL=egl python multiview2.py FOLDER POSES RENDERING coarse,fine,coarseinl,fineinl
"""
import sys, dataclasses
import numpy as np
from scipy.spatial import cKDTree
from ev import cached_scenes
from kdil_studio.matching.pipeline import match
from kdil_studio.template.model import Keypoint
folder, n, rendering = sys.argv[1], int(sys.argv[2]), sys.argv[3]
template, _, items, T0 = cached_scenes(folder, rendering, n)
test = items[10:]
unit = lambda f: f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
def with_features(t, feats):
    return dataclasses.replace(t, keypoints=tuple(Keypoint(k.name, k.position, f.astype(np.float32), k.pixel, k.camera) for k, f in zip(t.keypoints, feats)))
def evaluate(t):
    ec, ef = [], []
    for cloud, truth, j, T in test:
        c = match(t, cloud, method="coarse", seed=j); f = match(t, cloud, method="fine", seed=j)
        ec.append(np.linalg.norm(c.positions - truth, axis=1).mean()); ef.append(np.linalg.norm(f.positions - truth, axis=1))
    ef = np.concatenate(ef)
    return f"coarse {100*np.mean(ec):.2f} c+f {100*ef.mean():.2f} / {100*np.mean(ef < 0.03):.0f} %"
for mode in sys.argv[4].split(","):
    for m in [2, 4, 9]:
        t = template
        for rnd in range(2):
            feats = [unit(template.features)]
            for cloud, truth, j, _ in items[:m]:
                r = match(t, cloud, method="coarse" if mode.startswith("coarse") else "fine", seed=j)
                if mode.endswith("inl"):
                    ok = r.inliers if mode.startswith("coarse") else (r.point_index >= 0)
                else:
                    ok = np.ones(len(r.positions), bool)
                d, idx = cKDTree(cloud.points).query(r.positions)
                feats.append(np.where((ok & (d < 0.005))[:, None], unit(cloud.features[idx]), np.nan))
            t = with_features(template, unit(np.nanmean(np.stack(feats), 0)))
            print(f"{mode} pose 0 + {m} matched views, round {rnd + 1}: {evaluate(t)}", flush=True)
