"""Scan eval with cached scenes: python ev.py N_POSES renderings(comma) folders(comma) variants(comma: verify,noverify,vN)

`cached_scenes` (also used by rotation.py) renders a scan's poses once and keeps them in
/tmp/w42/cache: (FPS template on pose 0, its object-frame points, [(cloud, truth, pose index, pose)]).
"""
import os
import pickle
import sys
import time

import numpy as np

from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M, render_scene
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.template.model import Provenance, template_from_cloud
from kdil_studio.template.sampling import sample_keypoints

CACHE = "/tmp/w42/cache"
SEED = 0


def cached_scenes(folder: str, rendering: str, n: int):
    """(template, kp_obj, items) of one scan and rendering, the scan bench's poses and renders."""
    spec = next(s for s in scans.SCANS if s.folder == folder)
    path = f"{CACHE}/{folder}_{rendering.replace('/', '-')}_{n}.pkl"
    if os.path.exists(path):
        return pickle.load(open(path, "rb"))
    ex = get_extractor("kdil-dense")
    world = scans.ScanWorld(spec, rendering=rendering)
    rng = np.random.default_rng([SEED, len(spec.folder)])
    items = []
    for j in range(n):
        world.set_pose(*scans.random_pose(spec.kind, rng))
        scene = render_scene(world, ex, np.random.default_rng([SEED, j]), voxel=VOXEL_M,
                             workspace=scans.SCAN_WORKSPACE, seed=j)
        on = scene.object_index == 0
        if j == 0:
            idx = sample_keypoints(scene.cloud, 12, mask=on, seed=SEED)
            template = template_from_cloud(scene.cloud, idx, name="fps", category="scan", backend=ex.backend(),
                                           provenance=Provenance.now())
            kp_obj = scans.body_points_at(scene, world, template)
            T0 = world.pose()
            continue
        T = world.pose()
        truth = (kp_obj @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        items.append((scene.cloud, truth, j, T))
    world.close()
    data = (template, kp_obj, items, T0)
    os.makedirs(CACHE, exist_ok=True)
    pickle.dump(data, open(path, "wb"))
    return data


def main(n, renderings, folders, variants):
    for folder in folders:
        spec = next(s for s in scans.SCANS if s.folder == folder)
        for rendering in renderings:
            template, kp_obj, items, _ = cached_scenes(folder, rendering, n)
            shipped = scans.shipped_scan_templates(template.backend).get(spec.kind)
            labels = scans.load_labels()
            for var in variants:
                params = MatchParams(verify=False) if var == "noverify" else (MatchParams(verify_top=int(var[1:])) if var[0] == "v" and var[1:].isdigit() else MatchParams())
                out = {}
                t0 = time.time()
                hc = scans.HandleCheck(spec, scans.meshes_root()) if spec.kind == "mug" else None
                for cloud, truth, j, T in items:
                    for m, lab in (("top1","top1"),("coarse","coarse"),("fine","coarse+fine")):
                        r = match(template, cloud, method=m, params=params, seed=j)
                        out.setdefault(m, []).append(np.linalg.norm(r.positions - truth, axis=1))
                        if shipped is not None:
                            L = np.stack([labels[folder][nm] for nm in shipped.names])
                            st = (L @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
                            rs = match(shipped, cloud, method=m, params=params, seed=j)
                            out.setdefault("S" + m, []).append(np.linalg.norm(rs.positions - st, axis=1))
                            if hc is not None:
                                hc.add({("in", "shipped", lab): rs}, shipped, T)
                cells = []
                for m, lab in (("top1","top1"),("coarse","coarse"),("fine","c+f")):
                    e = np.concatenate(out[m]) * 100
                    cells.append(f"{lab} {e.mean():.2f}/{100*np.mean(e<3):.0f}")
                if shipped is not None:
                    cells.append("shipped:")
                    for m, lab in (("top1","top1"),("coarse","coarse"),("fine","c+f")):
                        e = np.concatenate(out["S" + m]) * 100
                        cells.append(f"{lab} {e.mean():.2f}/{100*np.mean(e<3):.0f}")
                    if hc is not None:
                        cells.append("handle-on-handle " + ", ".join(f"{k} {100*v:.0f}%" for k, v in hc.rates().items()))
                print(f"{folder} | {rendering} | {var} | " + " | ".join(cells) + f" | {len(items)} poses {time.time()-t0:.0f}s", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2].split(","), sys.argv[3].split(","), sys.argv[4].split(","))
