"""usage: mv_shipped.py MAX_VIEWS RENDERINGS TASK VIEWS(comma)
Shipped template with its keypoint features averaged over M reset seeds of the seen mug, matched on the scanned mugs."""
import sys, dataclasses
import numpy as np
from ev import cached_scenes
from kdil_studio.bench import scans
from kdil_studio.bench.shipped_templates import template_scene, build_template, named_indices
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching.pipeline import match
from kdil_studio.template.model import Keypoint
ex = get_extractor("kdil-dense")
unit = lambda f: f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
task = sys.argv[3]
env, scene = template_scene(task, ex, 0)
role = env.roles.index(task)
base = build_template(env, scene, role, ex.backend(), kind="named").template
env.close()
feats = {m: [unit(base.features[i])] for i, m in enumerate(base.names)}
for s in range(1, int(sys.argv[1])):
    env, sc = template_scene(task, ex, s)
    idx, names = named_indices(env, sc, role)
    for i, nm in zip(idx, names):
        if nm in feats:
            feats[nm].append(unit(sc.cloud.features[i]))
    env.close()
print({k: len(v) for k, v in feats.items()})
labels = scans.load_labels()
for m_views in [int(v) for v in sys.argv[4].split(",")]:
    t = dataclasses.replace(base, keypoints=tuple(dataclasses.replace(k, feature=unit(np.mean(feats[k.name][:m_views], 0)).astype(np.float32)) for k in base.keypoints))
    for folder in [f for f in labels if f.startswith(task)]:
        for rendering in sys.argv[2].split(","):
            _, _, items, _ = cached_scenes(folder, rendering, 31)
            L = np.stack([labels[folder][nm] for nm in t.names])
            e = []
            for cloud, truth, j, T in items:
                st = L @ T[:3, :3].T + T[:3, 3]
                e.append(np.linalg.norm(match(t, cloud, method="fine", seed=j).positions - st, axis=1))
            e = np.concatenate(e) * 100
            print(f"views {m_views}: {folder} {rendering} c+f {e.mean():.2f} / {np.mean(e < 3) * 100:.0f} %", flush=True)
