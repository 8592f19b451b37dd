"""surface_sim.py's layouts (layouts.py) with a third variant, `stf` (stf.py: the surface aligned,
then fine's keypoint refinement), and with GAMMA arguments `gate GAMMA` variants (stf.gated: fine
refines only the keypoints whose own surface covers the cloud by less than GAMMA). Prints cm / %
under 3 cm.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python stf_sim.py N mug tool drawer [--gate GAMMA ...]
"""
import sys

from layouts import fine, run
from stf import gate_args, gated, match_stf

args, gammas = gate_args(sys.argv[1:])


def variants(ex, env, template, surfaced):
    return {"c+f": fine(template), "c+f+surface": fine(surfaced),
            "stf": lambda cloud, seed: match_stf(surfaced, cloud, seed),
            **{f"gate {g}": lambda cloud, seed, g=g: match_stf(surfaced, cloud, seed, fit_fn=gated(g)) for g in gammas}}


run(int(args[0]), args[1:], variants)
