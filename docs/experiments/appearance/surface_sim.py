"""The product's surface stage on simulated same-instance scenes (layouts.py): the FPS template
without and with its surface, and with the surface plus views taught by matching it in 4 other
layouts (reset seeds 101-104; selfviews.py's `taught`, as the studio's *Add views by matching*),
c+f. Prints cm / % under 3 cm.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python surface_sim.py N mug tool drawer
"""
import sys

import numpy as np

from kdil_studio.bench.scenes import render_scene, reset_scene
from layouts import fine, run
from selfviews import taught


def variants(ex, env, template, surfaced):
    others = []
    for j in range(101, 105):
        reset_scene(env, j)
        others.append(render_scene(env, ex, np.random.default_rng([0, j]), seed=j))
    return {"c+f": fine(template), "c+f+surface": fine(surfaced), "+selfviews": fine(taught(surfaced, others))}


run(int(sys.argv[1]), sys.argv[2:], variants)
