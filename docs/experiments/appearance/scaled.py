"""rotation.py on the GSO mug scaled by S (0.75: its rim inside the training mugs' radii), to see
whether its width is why the fit turns (docs/appearance.md, section 5f).

usage: MUJOCO_GL=egl python scaled.py S RENDERING
"""
import sys, dataclasses
from kdil_studio.bench import scans
s = float(sys.argv[1])
scans.SCANS = tuple(dataclasses.replace(x, scale=x.scale * s) if x.folder == "mug_gso_cole_blue" else x for x in scans.SCANS)
import ev
ev.CACHE = f"/tmp/w42/cache_s{s}"
import rotation
rotation.main("mug_gso_cole_blue", 31, sys.argv[2], {})
