"""Test-time augmentation of the template frame (docs/appearance.md, section 5g): each FPS keypoint's
feature of pose 0 averaged with its features in the same frame rolled about the principal point
(-20..20 deg) and/or zoomed (0.8-1.25; the camera's focal length scaled), the feature maps warped
back to the frame; matched on the cached 30 poses.

usage: MUJOCO_GL=egl python tta.py FOLDER RENDERING
"""
import sys, dataclasses
import cv2
import numpy as np
from ev import cached_scenes, SEED
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M
from kdil_studio.features.registry import get_extractor
from kdil_studio.geometry.cloud import View, lift_views
from kdil_studio.geometry.scene import view_normals
from kdil_studio.sim.cameras import add_depth_noise
from kdil_studio.matching.pipeline import match
from kdil_studio.template.model import Keypoint
import mujoco

folder, rendering = sys.argv[1], sys.argv[2]
template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
spec = next(s for s in scans.SCANS if s.folder == folder)
ex = get_extractor("kdil-dense")
world = scans.ScanWorld(spec, rendering=rendering)
rng = np.random.default_rng([SEED, len(spec.folder)])
world.set_pose(*scans.random_pose(spec.kind, rng))
mujoco.mj_forward(world.model, world.data)
views = world.render_views()
names = [c.name for c in world.cameras]
nrng = np.random.default_rng([SEED, 0])
depths = [add_depth_noise(views[n].depth_m, nrng) for n in names]

def fmaps(angle, scale):
    out = []
    for n, z, cam in zip(names, depths, world.cameras):
        rgb = views[n].rgb
        H, W = rgb.shape[:2]
        M = cv2.getRotationMatrix2D((cam.cx, cam.cy), angle, scale)
        r = cv2.warpAffine(rgb, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        zz = cv2.warpAffine(z, M, (W, H), flags=cv2.INTER_NEAREST, borderValue=0)
        c2 = dataclasses.replace(cam, fx=cam.fx * scale, fy=cam.fy * scale)
        nm = view_normals(zz, c2) if ex.uses_normals else None
        f = ex.extract(r[None], normals=None if nm is None else nm[None]).features[0]
        h, w, d = f.shape
        # back to the original image: feature cell (i, j) <-> pixel ((j+.5)*W/w, ...)
        sx = W / w
        Mi = cv2.invertAffineTransform(M)
        # map original cell centres -> warped cell coords
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        px = (jj + 0.5) * sx; py = (ii + 0.5) * sx
        wx = M[0, 0] * px + M[0, 1] * py + M[0, 2]; wy = M[1, 0] * px + M[1, 1] * py + M[1, 2]
        mx = (wx / sx - 0.5).astype(np.float32); my = (wy / sx - 0.5).astype(np.float32)
        g = np.stack([cv2.remap(np.ascontiguousarray(f[..., k]), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for k in range(d)], -1)
        out.append(g)
    return out

def cloud_with(maps):
    inputs = [View(views[n].rgb, depths[i], cam, i, features=maps[i]) for i, (n, cam) in enumerate(zip(names, world.cameras))]
    return lift_views(inputs, scans.SCAN_WORKSPACE, VOXEL_M)

base = cloud_with(fmaps(0, 1.0))
from scipy.spatial import cKDTree
idx = cKDTree(base.points).query(np.stack([k.position for k in template.keypoints]))[1]
print("template points reproduced:", float(np.abs(base.points[idx] - np.stack([k.position for k in template.keypoints])).max()),
      "feature diff", float(np.abs(base.features[idx] - template.features).max()))

def evaluate(label, feats):
    t = dataclasses.replace(template, keypoints=tuple(Keypoint(k.name, k.position, f.astype(np.float32), k.pixel, k.camera) for k, f in zip(template.keypoints, feats)))
    ec, ef = [], []
    for cloud, truth, j, T in items:
        c = match(t, cloud, method="coarse", seed=j); f = match(t, cloud, method="fine", seed=j)
        ec.append(np.linalg.norm(c.positions - truth, axis=1).mean()); ef.append(np.linalg.norm(f.positions - truth, axis=1))
    ef = np.concatenate(ef)
    print(f"{folder} {rendering} {label}: coarse {100*np.mean(ec):.2f} c+f {100*ef.mean():.2f} / {100*np.mean(ef < 0.03):.0f} %", flush=True)

evaluate("plain", template.features)
augs = {"roll": [(a, 1.0) for a in (-20, -10, 10, 20)], "zoom": [(0, s) for s in (0.8, 0.9, 1.1, 1.25)],
        "both": [(a, s) for a in (-15, 0, 15) for s in (0.85, 1.0, 1.15) if (a, s) != (0, 1.0)]}
for label, aug in augs.items():
    acc = template.features.astype(np.float64).copy()
    for a, s in aug:
        c = cloud_with(fmaps(a, s))
        acc += c.features[idx]
    acc /= np.linalg.norm(acc, axis=1, keepdims=True)
    evaluate(f"tta-{label}({len(aug)+1})", acc)
