"""The surface stage across instances: `bench matching`'s simulated protocol (matching_accuracy.run_category:
the seen instance's FPS template, TEMPLATE_SEED layout, matched on unseen instances) with a third template,
`fps+surface`, the FPS one with the surface object_surface records from the seen instance's segmentation
mask. A studio template made on one mug and used on other mugs is this case. Prints the c+f rows (table in).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python surface_unseen.py N mug tool drawer
"""
import sys

import numpy as np

from kdil_studio.bench import matching_accuracy as ma
from kdil_studio.matching import pipeline
from kdil_studio.bench.matching_accuracy import ROW_FIELDS, run_category
from kdil_studio.features.registry import get_extractor
from kdil_studio.template.surface import object_surface

surfaces = {}
build = ma.build_template


def build_and_record(env, tscene, role, backend, kind, seed=0):
    built = build(env, tscene, role, backend, kind=kind, seed=seed)
    if kind == "fps":
        surfaces["fps"] = object_surface(tscene.cloud.points, tscene.object_index == role, built.template.positions)
    return built


job = ma.SceneJob


def job_with_surface(category, extractor, templates, oracles, parts, params, seed, instances):
    templates["fps+surface"] = templates["fps"].with_surface(surfaces["fps"])
    oracles["fps+surface"], parts["fps+surface"] = oracles["fps"], parts["fps"]
    return job(category, extractor, templates, oracles, parts, params, seed, instances)


coverage = []
refine = pipeline.refine_surface


def refine_and_record(*args):
    """pipeline.refine_surface, recording the chosen candidate's coverage and index."""
    fit = refine(*args)
    coverage.append((float(fit.coverage[fit.chosen]), fit.chosen))
    return fit


ma.build_template, ma.SceneJob, pipeline.refine_surface = build_and_record, job_with_surface, refine_and_record
n = int(sys.argv[1])
ex = get_extractor("kdil-dense")
for category in sys.argv[2:]:
    tally, _ = run_category(category, ex, n)
    rows = [r for r in tally.rows(ROW_FIELDS) if r["method"] == "coarse+fine" and r["table"] == "in"
            and r["backend"] == ex.backend().name]
    print(f"{category} ({n} unseen scenes): " + " | ".join(
        f"{r['template']} {r['mean_error_cm']:.2f}/{100 * r['matched_rate']:.0f} ({r['median_ms']:.0f} ms)"
        for r in sorted(rows, key=lambda r: r["template"])), flush=True)
    c = np.array([x for x, _ in coverage])
    print(f"  chosen coverage, {len(c)} matches: quantiles 10/50/90 % {np.percentile(c, [10, 50, 90]).round(3).tolist()}; "
          f"coarse kept in {sum(ch == 0 for _, ch in coverage)}", flush=True)
    coverage.clear()
