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
from kdil_studio.template.surface import object_surface

surfaces = {}
build, job = ma.build_template, ma.SceneJob


def build_and_record(env, tscene, role, backend, kind, seed=0):
    """ma.build_template, recording the FPS template's surface on the seen instance."""
    built = build(env, tscene, role, backend, kind=kind, seed=seed)
    if kind == "fps":
        surfaces["fps"] = object_surface(tscene.cloud.points, tscene.object_index == role, built.template.positions)
    return built


def surface_job(more=lambda surface: {}):
    """ma.SceneJob with template `fps+surface` added, and a template per ``more(surface)`` entry:
    {name: surface} -> the FPS template with that surface."""
    def job_with_surface(category, extractor, templates, oracles, parts, params, seed, instances):
        for name, surface in {"fps+surface": surfaces["fps"], **more(surfaces["fps"])}.items():
            templates[name] = templates["fps"].with_surface(surface)
            oracles[name], parts[name] = oracles["fps"], parts["fps"]
        return job(category, extractor, templates, oracles, parts, params, seed, instances)
    return job_with_surface


def print_rows(category, n, ex):
    """Run ``category`` on ``n`` unseen scenes and print its c+f rows (table in), every template."""
    tally, _ = run_category(category, ex, n)
    rows = [r for r in tally.rows(ROW_FIELDS) if r["method"] == "coarse+fine" and r["table"] == "in"
            and r["backend"] == ex.backend().name]
    print(f"{category} ({n} unseen scenes): " + " | ".join(
        f"{r['template']} {r['mean_error_cm']:.2f}/{100 * r['matched_rate']:.0f} ({r['median_ms']:.0f} ms)"
        for r in sorted(rows, key=lambda r: r["template"])), flush=True)


coverage = []
refine = pipeline.refine_surface


def refine_and_record(*args):
    """pipeline.refine_surface, recording the chosen candidate's coverage and index."""
    fit = refine(*args)
    coverage.append((float(fit.coverage[fit.chosen]), fit.chosen))
    return fit


if __name__ == "__main__":
    from kdil_studio.features.registry import get_extractor

    ma.build_template, ma.SceneJob, pipeline.refine_surface = build_and_record, surface_job(), refine_and_record
    ex = get_extractor("kdil-dense")
    for category in sys.argv[2:]:
        print_rows(category, int(sys.argv[1]), ex)
        c = np.array([x for x, _ in coverage])
        print(f"  chosen coverage, {len(c)} matches: quantiles 10/50/90 % {np.percentile(c, [10, 50, 90]).round(3).tolist()}; "
              f"coarse kept in {sum(ch == 0 for _, ch in coverage)}", flush=True)
        coverage.clear()
