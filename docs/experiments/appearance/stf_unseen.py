"""Surface, then fine, across instances: surface_unseen.py's protocol with a fourth template,
`fps+stf`, the `fps+surface` template whose keypoints, once the surface is aligned, are refined one
by one as fine matching does for a template without a surface (kdil_studio.matching.fine.refine,
starting from the surface-aligned keypoints), and with GAMMA arguments `fps+gate GAMMA` templates
(stf.gated: fine refines only the keypoints whose own surface covers the cloud by less than GAMMA). Fine's neighbourhood search is what follows another
instance's shape; the rigid surface cannot. Prints the c+f rows (table in).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python stf_unseen.py N mug tool drawer [--gate GAMMA ...]
"""
import sys

from kdil_studio.bench import matching_accuracy as ma
from kdil_studio.matching import pipeline
from kdil_studio.bench.matching_accuracy import ROW_FIELDS, run_category
from kdil_studio.features.registry import get_extractor
from kdil_studio.template.surface import object_surface
from stf import gated, surface_then_fine

surfaces, fit_fns = {}, {}
build, job, refine_surface = ma.build_template, ma.SceneJob, pipeline.refine_surface


def build_and_record(env, tscene, role, backend, kind, seed=0):
    built = build(env, tscene, role, backend, kind=kind, seed=seed)
    if kind == "fps":
        surfaces["fps"] = object_surface(tscene.cloud.points, tscene.object_index == role, built.template.positions)
    return built


def job_with_surface(category, extractor, templates, oracles, parts, params, seed, instances):
    templates["fps+surface"] = templates["fps"].with_surface(surfaces["fps"])
    # the template copies its surface, so a variant is told apart by a point or more fewer
    size = len(surfaces["fps"])
    variants = {"fps+stf": surface_then_fine} | {f"fps+gate {g}": gated(g) for g in gammas}
    for i, (name, fn) in enumerate(variants.items(), start=1):
        templates[name] = templates["fps"].with_surface(surfaces["fps"][:-i])
        fit_fns[size - i] = fn
    for name in ("fps+surface", *variants):
        oracles[name], parts[name] = oracles["fps"], parts["fps"]
    return job(category, extractor, templates, oracles, parts, params, seed, instances)


def by_variant(surface, coarse, template_positions, points, sim, params):
    fn = fit_fns.get(len(surface), refine_surface)
    return fn(surface, coarse, template_positions, points, sim, params)


ma.build_template, ma.SceneJob, pipeline.refine_surface = build_and_record, job_with_surface, by_variant
args = sys.argv[1:]
gammas = [float(g) for g in args[args.index("--gate") + 1:]] if "--gate" in args else []
args = args[:args.index("--gate")] if "--gate" in args else args
n = int(args[0])
ex = get_extractor("kdil-dense")
for category in args[1:]:
    tally, _ = run_category(category, ex, n)
    rows = [r for r in tally.rows(ROW_FIELDS) if r["method"] == "coarse+fine" and r["table"] == "in"
            and r["backend"] == ex.backend().name]
    print(f"{category} ({n} unseen scenes): " + " | ".join(
        f"{r['template']} {r['mean_error_cm']:.2f}/{100 * r['matched_rate']:.0f} ({r['median_ms']:.0f} ms)"
        for r in sorted(rows, key=lambda r: r["template"])), flush=True)
