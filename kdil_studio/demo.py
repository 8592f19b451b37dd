"""The built-in demo: a small demo session of simulated demonstrations, and the KDIL
matching core end to end on generated scenes.

The demo session (``sessions/demo/``) is the mug task's: a few expert demonstrations on the
seen and unseen mugs, recorded by both cameras, generated once when missing, with the
shipped templates to start from. A knowledge template is sampled (farthest point sampling over position + color +
feature) on one canonical procedural mug, saved and validated like a user's template,
then matched onto scenes where the mug is scaled, rotated, tilted, 30 % occluded and
surrounded by look-alike clutter. The error of every method against the known answer
is printed.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from kdil_studio.data import synthetic
from kdil_studio.data.dataset import EpisodeDataset
from kdil_studio.geometry.cloud import SemanticCloud
from kdil_studio.matching.pipeline import match
from kdil_studio.template.model import KnowledgeTemplate
from kdil_studio.template.sampling import sample_keypoints

METHODS = ("top1", "coarse", "fine")
DEMO_SESSION = "demo"
DEMO_TASK = "mug"
"""The demo session's task (its preset)."""
DEMO_EPISODES = {"seen": 3, "unseen": 2}
"""Demonstrations per split in the demo session (a few, so it builds in about a minute)."""
MATCHED_CM = 3.0
"""A keypoint counts as matched when it lies within this distance of the truth (the paper's Table IV)."""


def object_cloud(obj: synthetic.SyntheticObject) -> SemanticCloud:
    """The canonical synthetic object as a :class:`SemanticCloud` (no source pixels)."""
    n = len(obj.points)
    return SemanticCloud(
        points=obj.points,
        colors=synthetic.PART_COLORS[obj.part_ids],
        features=obj.features,
        pixels=np.full((n, 2), -1, dtype=np.int32),
        camera_index=np.full(n, -1, dtype=np.int16),
    )


def ensure_demo_session(root: Path, name: str = DEMO_SESSION, echo: Callable[[str], None] = print):
    """The demo session ``root/<name>``: the mug task's preset, ``mug_seen.zarr`` and
    ``mug_unseen.zarr`` (generated when missing), and the shipped templates as its starting
    templates (drafts and files, so that Match all and Train work at once; annotate your own
    to replace them). Returns the :class:`~kdil_studio.session.session.Session`.

    Generation writes to a temporary name and renames it when complete, so an
    interrupted run leaves no half dataset that later looks finished.
    """
    from kdil_studio.sim.generate import generate
    from kdil_studio.sim.presets import create_preset_session, seed_templates

    sess = create_preset_session(name, DEMO_TASK, root)
    for split, episodes in DEMO_EPISODES.items():
        path = sess.folder / f"{DEMO_TASK}_{split}.zarr"
        if path.exists():
            EpisodeDataset.open(path)  # a broken store is reported, not silently reused
            continue
        partial = path.with_name(path.name + ".partial")
        if partial.exists():
            shutil.rmtree(partial)
        echo(f"generating {episodes} {split} {DEMO_TASK} demonstrations -> {path}")
        generate(DEMO_TASK, episodes, split, seed=0, out=partial)
        partial.rename(path)
    for role in seed_templates(sess):
        echo(f"template {role}: the shipped {role} template to start from (annotate your own in the studio)")
    return sess


def run_demo(
    seed: int = 0,
    n_scenes: int = 10,
    k: int = 12,
    dim: int = 384,
    out_dir: Path = Path("sessions/demo"),
    echo: Callable[[str], None] = print,
) -> dict[str, dict[str, float]]:
    """Sample a template, save and reload it, match it on ``n_scenes`` scenes, print errors.

    Returns:
        Per method: ``median_error_mm``, ``mean_error_mm``, ``matched_rate`` (fraction
        within :data:`MATCHED_CM`) and ``median_ms``.
    """
    rng = np.random.default_rng(seed)
    obj = synthetic.make_object(rng, dim=dim)
    indices = sample_keypoints(object_cloud(obj), k, seed=seed)
    path = out_dir / "synthetic" / "synthetic-mug.json"  # beside the session's own templates/, not among them
    synthetic.make_template(obj, indices).save(path)
    template = KnowledgeTemplate.load(path)
    echo(f"template: {path} — {k} keypoints sampled by FPS over position + color + feature")

    errors: dict[str, list[np.ndarray]] = {m: [] for m in METHODS}
    times: dict[str, list[float]] = {m: [] for m in METHODS}
    for i in range(n_scenes):
        scene = synthetic.make_scene(rng, obj)
        truth = scene.true_positions(template.positions)
        for method in METHODS:
            result = match(template, scene.cloud, method=method, seed=i)
            errors[method].append(np.linalg.norm(result.positions - truth, axis=1))
            times[method].append(result.timings_ms["total"])

    summary: dict[str, dict[str, float]] = {}
    echo(f"\nmatched {k} keypoints on {n_scenes} scenes (random Sim3, 30% occluded, look-alike clutter)")
    echo(f"{'method':<8} {'median mm':>10} {'mean mm':>9} {'< 3 cm':>7} {'median ms':>10}")
    for method in METHODS:
        err = np.concatenate(errors[method]) * 1000.0
        row = {
            "median_error_mm": float(np.median(err)),
            "mean_error_mm": float(err.mean()),
            "matched_rate": float(np.mean(err < MATCHED_CM * 10.0)),
            "median_ms": float(np.median(times[method])),
        }
        summary[method] = row
        echo(
            f"{method:<8} {row['median_error_mm']:>10.1f} {row['mean_error_mm']:>9.1f} "
            f"{row['matched_rate']:>7.0%} {row['median_ms']:>10.1f}"
        )
    return summary
