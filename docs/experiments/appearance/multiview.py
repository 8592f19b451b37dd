"""FPS template of pose 0 with each keypoint's feature averaged over m more poses, the same surface
points located by the ground truth (what a user's extra clicks give), matched on poses 11-30
(docs/appearance.md, section 5f).

usage: MUJOCO_GL=egl python multiview.py FOLDER POSES RENDERING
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
runs = [("pose 0 + %d more views averaged" % m, items[:m]) for m in [0, 1, 2, 4, 9]]
runs += [("pose 0 + pose %d" % items[i][2], [items[i]]) for i in range(10)]  # which one extra view
for label, extra in runs:
    feats = [template.features / np.linalg.norm(template.features, axis=1, keepdims=True)]
    for cloud, truth, _, _ in extra:
        d, idx = cKDTree(cloud.points).query(truth)
        f = cloud.features[idx] / np.linalg.norm(cloud.features[idx], axis=1, keepdims=True)
        feats.append(np.where((d < 0.005)[:, None], f, np.nan))
    mean = np.nanmean(np.stack(feats), 0)
    t = dataclasses.replace(template, keypoints=tuple(Keypoint(k.name, k.position, f.astype(np.float32), k.pixel, k.camera) for k, f in zip(template.keypoints, mean)))
    ec, ef = [], []
    for cloud, truth, j, T in test:
        c = match(t, cloud, method="coarse", seed=j); f = match(t, cloud, method="fine", seed=j)
        ec.append(np.linalg.norm(c.positions - truth, axis=1).mean()); ef.append(np.linalg.norm(f.positions - truth, axis=1))
    ef = np.concatenate(ef)
    print(f"{label}: coarse {100*np.mean(ec):.2f} c+f {100*ef.mean():.2f} / {100*np.mean(ef < 0.03):.0f} % on poses 11-30", flush=True)
