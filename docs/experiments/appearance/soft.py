"""A softer choice among the surface stage's candidates (docs/appearance.md, section 5h): the
product keeps the best-covering candidate among those whose verification is within tau of the
coarse fit's, and icp_speed.py found that choice flips under small ICP changes. Here the
keypoints are instead the mean of the allowed candidates' keypoints weighted by
exp((coverage - best coverage) / T); T = 0 is the product's rule. Every match is run once with
the product's stage, its candidates recorded, and each T applied to them. c+f, table in.

usage: MUJOCO_GL=egl OMP_NUM_THREADS=2 python soft.py scans [FOLDER/RENDERING ...]
       MUJOCO_GL=egl OMP_NUM_THREADS=2 python soft.py sim N mug tool drawer
"""
import sys

import numpy as np

from kdil_studio.matching import pipeline
from kdil_studio.matching import surface as S
from kdil_studio.matching.pipeline import match

TEMPERATURES = (0.0, 0.005, 0.02, 0.05, 0.1, 0.2, 1.0)
moves, record = [], []
icp, refine = S._icp, pipeline.refine_surface


def icp_and_record(*args):
    t = icp(*args)
    moves.append(t)
    return t


def refine_and_record(surface, coarse, template_positions, points, sim, params):
    """pipeline.refine_surface, recording (candidates' keypoints (C, K, 3), coverage (C,), allowed (C,))."""
    moves.clear()
    fit = refine(surface, coarse, template_positions, points, sim, params)
    m0 = coarse.matrix().astype(np.float64)
    kp = template_positions.astype(np.float64)
    matrices = [t @ m0 for t in [np.eye(4)] + moves]
    predicted = np.stack([kp @ m[:3, :3].T + m[:3, 3] for m in matrices])
    record.append((predicted, fit.coverage.astype(np.float64),
                   fit.verification >= fit.verification[0] - params.surface_tau))
    return fit


def soft(predicted, coverage, allowed, T):
    """(K, 3) keypoints by temperature ``T`` (0: the best-covering allowed candidate)."""
    best = np.max(np.where(allowed, coverage, -1.0))
    if T == 0:
        return predicted[int(np.argmax(np.where(allowed, coverage, -1.0)))]
    w = np.where(allowed, np.exp((coverage - best) / T), 0.0)
    return np.einsum("c,ckd->kd", w / w.sum(), predicted)


S._icp, pipeline.refine_surface = icp_and_record, refine_and_record


def by_temperature(template):
    """{f"T={T}": fn(cloud, seed)} sharing one product match per (cloud, seed)."""
    cache = {}

    def at(T):
        def fn(cloud, seed):
            key = (id(cloud), seed)
            if key not in cache:
                record.clear()
                r = match(template, cloud, method="fine", seed=seed)
                cache.clear()
                cache[key] = (r, record[0] if record else None)
            r, rec = cache[key]
            return r if rec is None else type("R", (), {"positions": soft(*rec, T).astype(np.float32)})()
        return fn
    return {f"T={T:g}": at(T) for T in TEMPERATURES}


def scans(rows):
    from ev import cached_scenes
    from surface import ROWS, pose0_surface

    met = dict.fromkeys((f"T={T:g}" for T in TEMPERATURES), 0)
    means = {k: [] for k in met}
    for folder, rendering in rows or ROWS:
        template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
        fns = by_temperature(template.with_surface(pose0_surface(folder, rendering, template)))
        err = {k: [] for k in fns}
        for cloud, truth, j, T in items:
            for k, fn in fns.items():
                err[k].append(np.linalg.norm(fn(cloud, j).positions - truth, axis=1))
        cells = []
        for k, e in err.items():
            e = np.concatenate(e)
            met[k] += bool(e.mean() <= 0.015 and np.mean(e < 0.03) >= 0.9)
            means[k].append(e.mean())
            cells.append(f"{k} {100 * e.mean():.2f}/{100 * np.mean(e < 0.03):.0f}")
        print(f"{folder} {rendering}: " + " | ".join(cells), flush=True)
    print("rows <= 1.5 cm and >= 90 %: " + ", ".join(f"{k} {m} (mean {100 * np.mean(means[k]):.3f})" for k, m in met.items()))


if __name__ == "__main__":
    if sys.argv[1] == "scans":
        scans([tuple(a.split("/", 1)) for a in sys.argv[2:]])
    else:
        from layouts import run

        run(int(sys.argv[2]), sys.argv[3:], lambda ex, env, template, surfaced: by_temperature(surfaced))
