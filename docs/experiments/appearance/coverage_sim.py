"""surface_sim.py with pipeline.refine_surface wrapped to record the chosen candidate's coverage: after each
category's line, the 10/50/90 % quantiles over its matches (the surface and +selfviews variants, and the
matches that taught the views). Compared with surface_unseen.py's (other instances) to see whether coverage
tells a template's own object from another instance (it does not: surface_sim_coverage.txt).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python coverage_sim.py 30 mug tool
"""
import builtins
import runpy
import sys

import numpy as np

from kdil_studio.matching import pipeline

coverage = []
refine = pipeline.refine_surface


def refine_and_record(*args):
    fit = refine(*args)
    coverage.append(float(fit.coverage[fit.chosen]))
    return fit


def print_and_report(*args, **kwargs):
    """print, then the coverage quantiles of the matches since the last line (surface_sim.py prints a line per category)."""
    show(*args, **kwargs)
    if coverage:
        c = np.array(coverage)
        show(f"  chosen coverage {len(c)}: 10/50/90 % {np.percentile(c, [10, 50, 90]).round(3).tolist()} "
             f"min {c.min():.3f}", flush=True)
        coverage.clear()


show = builtins.print
pipeline.refine_surface, builtins.print = refine_and_record, print_and_report
sys.argv = ["surface_sim.py"] + sys.argv[1:]
runpy.run_path("surface_sim.py", run_name="__main__")
