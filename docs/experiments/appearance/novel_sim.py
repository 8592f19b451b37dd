"""Views synthesised from the template frame alone (novelviews.py) on simulated same-instance
layouts (layouts.py): the FPS template with and without its surface, and each with the views of
the object turned by each angle set, c+f. Prints cm / % under 3 cm.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python novel_sim.py N ANGLES[;ANGLES...] mug tool drawer
"""
import os
import sys

from layouts import fine, run
from novelviews import env_frame, halves, synthesised

SETS = [[float(a) for a in s.split(",")] for s in sys.argv[2].split(";")]
GATE = tuple(float(x) if "." in x else int(x) for x in os.environ["HOLE_GATE"].split(",")) if "HOLE_GATE" in os.environ else None
"""novelviews.synthesised's hole_gate, from HOLE_GATE=RADIUS_PX,SHARE (e.g. 12,0.05)."""


def variants(ex, env, template, surfaced):
    frame = env_frame(env, env.roles.index(template.category))
    out = {"c+f": fine(template), "c+f+surface": fine(surfaced)}
    for angles in SETS:
        obs = synthesised(template, frame, angles, GATE)
        tag = "/".join(f"{a:g}" for a in angles if a > 0)
        out[f"+synth{tag}"] = fine(template.with_views(obs))
        out[f"+synth{tag}+surface"] = fine(surfaced.with_views(obs))
        out[f"+synth{tag}/2"] = fine(template.with_views(halves(obs)))
        out[f"+synth{tag}/2+surface"] = fine(surfaced.with_views(halves(obs)))
        print(f"  {tag}: {sum(map(len, obs))} views", flush=True)
    return out


run(int(sys.argv[1]), sys.argv[3:], variants)
