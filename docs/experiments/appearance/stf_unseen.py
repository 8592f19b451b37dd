"""Surface, then fine, across instances: surface_unseen.py's protocol with a fourth template,
`fps+stf`, the `fps+surface` template whose keypoints, once the surface is aligned, are refined one
by one as fine matching does for a template without a surface (kdil_studio.matching.fine.refine,
starting from the surface-aligned keypoints), and with GAMMA arguments `fps+gate GAMMA` templates
(stf.gated: fine refines only the keypoints whose own surface covers the cloud by less than GAMMA). Fine's
neighbourhood search is what follows another instance's shape; the rigid surface cannot. Prints the
c+f rows (table in).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python stf_unseen.py N mug tool drawer [--gate GAMMA ...]
"""
import sys

from kdil_studio.bench import matching_accuracy as ma
from kdil_studio.features.registry import get_extractor
from kdil_studio.matching import pipeline
from stf import gate_args, gated, surface_then_fine
from surface_unseen import build_and_record, print_rows, surface_job

args, gammas = gate_args(sys.argv[1:])
fit_fns = {}
refine_surface = pipeline.refine_surface


def variant_surfaces(surface):
    """The variants' templates: the template copies its surface, so a variant is told apart by a
    point or more fewer, and its fit function is registered under that size."""
    variants = {"fps+stf": surface_then_fine} | {f"fps+gate {g}": gated(g) for g in gammas}
    out = {}
    for i, (name, fn) in enumerate(variants.items(), start=1):
        out[name] = surface[:-i]
        fit_fns[len(surface) - i] = fn
    return out


def by_variant(surface, coarse, template_positions, points, sim, params):
    fn = fit_fns.get(len(surface), refine_surface)
    return fn(surface, coarse, template_positions, points, sim, params)


ma.build_template, ma.SceneJob = build_and_record, surface_job(variant_surfaces)
pipeline.refine_surface = by_variant
ex = get_extractor("kdil-dense")
for category in args[1:]:
    print_rows(category, int(args[0]), ex)
