"""Views synthesised from the template frame alone (novelviews.py) across instances: surface_unseen.py's
protocol (`bench matching`'s: the seen instance's FPS template matched on unseen instances) with
templates `fps+synth` (the FPS template with the views of the seen instance turned by ANGLES) and
`fps+synth+surface`, and `fps+synth/2` (novelviews.halves). Prints the c+f rows (table in).

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python novel_unseen.py N ANGLES mug tool drawer
"""
import sys

from kdil_studio.bench import matching_accuracy as ma
from kdil_studio.features.registry import get_extractor
from novelviews import env_frame, halves, synthesised
from surface_unseen import build_and_record, print_rows, surfaces

ANGLES = [float(a) for a in sys.argv[2].split(",")]
observed = {}
job = ma.SceneJob


def build_record_views(env, tscene, role, backend, kind, seed=0):
    """surface_unseen.build_and_record, also synthesising the FPS template's views on the seen instance."""
    built = build_and_record(env, tscene, role, backend, kind, seed=seed)
    if kind == "fps":
        observed["fps"] = synthesised(built.template, env_frame(env, role), ANGLES)
    return built


def job_with_views(category, extractor, templates, oracles, parts, params, seed, instances):
    viewed = templates["fps"].with_views(observed["fps"])
    for name, t in {"fps+surface": templates["fps"].with_surface(surfaces["fps"]), "fps+synth": viewed,
                    "fps+synth+surface": viewed.with_surface(surfaces["fps"]),
                    "fps+synth/2": templates["fps"].with_views(halves(observed["fps"]))}.items():
        templates[name] = t
        oracles[name], parts[name] = oracles["fps"], parts["fps"]
    return job(category, extractor, templates, oracles, parts, params, seed, instances)


ma.build_template, ma.SceneJob = build_record_views, job_with_views
ex = get_extractor("kdil-dense")
for category in sys.argv[3:]:
    print_rows(category, int(sys.argv[1]), ex)
