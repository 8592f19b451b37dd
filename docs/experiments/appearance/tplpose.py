"""The FPS keypoints of pose 0 given the features of another pose (the same surface points, by the
ground truth), matched on the other poses: how much the template's view decides (docs/appearance.md, section 5f).

usage: MUJOCO_GL=egl python tplpose.py FOLDER POSES RENDERING
"""
import sys, dataclasses
import numpy as np
from scipy.spatial import cKDTree
from ev import cached_scenes
from kdil_studio.matching.pipeline import match
from kdil_studio.template.model import Keypoint
folder, n, rendering = sys.argv[1], int(sys.argv[2]), sys.argv[3]
template, _, items, T0 = cached_scenes(folder, rendering, n)
for i in [None, 0, 4, 9, 14, 19, 24]:
    if i is None:
        t = template
    else:
        cloud, truth, _, _ = items[i]
        idx = cKDTree(cloud.points).query(truth)[1]
        t = dataclasses.replace(template, keypoints=tuple(Keypoint(k.name, cloud.points[q].astype(np.float32), cloud.features[q], k.pixel, k.camera) for k, q in zip(template.keypoints, idx)))
    ec, ef, yaws = [], [], []
    for m, (cloud, truth, j, T) in enumerate(items):
        if m == i:
            continue
        c = match(t, cloud, method="coarse", seed=j); f = match(t, cloud, method="fine", seed=j)
        ec.append(np.linalg.norm(c.positions - truth, axis=1).mean()); ef.append(np.linalg.norm(f.positions - truth, axis=1))
    ef = np.concatenate(ef)
    print(f"template from {'pose 0 (FPS)' if i is None else f'matched pose {items[i][2]}'}: coarse {100*np.mean(ec):.2f} c+f {100*ef.mean():.2f} / {100*np.mean(ef < 0.03):.0f} %", flush=True)
