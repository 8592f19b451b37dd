"""The scan bench's rows (`scans.run`: fps, fps+views, shipped; table in) for other weights and some scans
(docs/appearance.md, section 5g).

usage: MUJOCO_GL=egl python ev_weights.py WEIGHTS|shipped FOLDERS(comma) [RENDERINGS(comma)|mujoco|raycast|all]
"""
import sys, time
from pathlib import Path
import numpy as np
from kdil_studio.bench import scans
from kdil_studio.features.registry import get_extractor

w = None if sys.argv[1] == "shipped" else Path(sys.argv[1])
folders = tuple(sys.argv[2].split(","))
rend = sys.argv[3] if len(sys.argv) > 3 else "all"
renderings = scans.RENDERER_SETS[rend] if rend in scans.RENDERER_SETS else tuple(rend.split(","))
ex = get_extractor("kdil-dense", weights=w)
t0 = time.time()
rows, info = scans.run(ex, renderings=renderings, folders=folders)
for r in rows:
    if r["table"] == "in" and r["backend"] != "oracle":
        print(f"{r['category']} | {r['template']} | {r['method']} | {r['mean_error_cm']:.2f} / {100 * r['matched_rate']:.0f}", flush=True)
print(f"{time.time() - t0:.0f} s")
