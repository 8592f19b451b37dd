"""Building the shipped knowledge templates (``kdil_studio/templates/<object>.json``), one per task object.

Each is built on the *seen* instance of its task, in the layout of reset seed
:data:`TEMPLATE_SEED`, from the fused cloud of both cameras (depth noise on, features of
the named backend; :func:`kdil_studio.bench.scenes.render_scene`):

- **named** (used where at least :data:`NAMED_MIN_VISIBLE` of the instance's semantic
  keypoints are visible): every ground-truth keypoint of the object that has a cloud
  point of the object within :data:`VISIBLE_RADIUS_M` becomes a template keypoint at
  its nearest such point, keeping the keypoint's name (``handle_top``, ``rim_left`` ...).
  The ground truth is used only to *name and place* the clicks a user would make; the
  features come from the cloud like any hand-picked template. Each keypoint of an object
  in :data:`PART_OBJECTS` declares the simulator's part it lies on (the mug's ``body`` and
  ``handle``), as a user would group them.
- **fps** otherwise: :data:`FPS_K` keypoints by farthest point sampling over position +
  color + feature inside the object's segmentation mask
  (:func:`kdil_studio.template.sampling.sample_keypoints`).

The shipped files then average each keypoint's feature over :data:`SHIPPED_VIEWS` layouts
of the same instance (:func:`located_features`, :meth:`KnowledgeTemplate.with_views`): a
feature from one view carries that view's bias. The benchmark's named and FPS templates
(:func:`build_template` alone) stay single-view, the paper's protocol.

:func:`build_shipped_templates` writes the files and says which rule each one used.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.template.model import MAX_VIEWS, FeatureBackend, KnowledgeTemplate, Provenance, template_from_cloud
from kdil_studio.template.sampling import sample_keypoints

TEMPLATE_SEED = 0
"""Reset seed of the seen-instance scene every shipped and benchmark template is built on."""
FPS_K = 12
"""Keypoints of an FPS template (issue: K = 12)."""
NAMED_MIN_VISIBLE = 3
"""A named template needs this many visible semantic keypoints (a similarity needs 3)."""
VISIBLE_RADIUS_M = 0.008
"""A semantic keypoint is visible when a cloud point of its object lies this close (metres)."""
PART_OBJECTS = ("mug", "tool")
"""Categories whose named templates declare parts (``Keypoint.part``). Fine matching with
parts, 12 scan poses, MuJoCo textured, shipped template, mean over its keypoints, parts off /
on: GSO mug 1.97 / 1.53 cm, YCB mug 1.00 / 0.97; fork 1.66 / 1.62, spoon 3.12 / 3.05,
spatula 4.16 / 3.84 (docs/appearance.md, section 5e)."""
SHIPPED_VIEWS = 8
"""Layouts (reset seeds ``TEMPLATE_SEED + i``) of the seen instance whose features a shipped
keypoint averages, where it is visible. Chosen on the simulated unseen instances
(docs/appearance.md, section 5f)."""
OBJECTS: dict[str, tuple[str, str]] = {
    "mug": ("mug", "mug"),
    "coaster": ("mug", "coaster"),
    "tool": ("tool", "tool"),
    "holder": ("tool", "holder"),
    "drawer": ("drawer", "drawer"),
}
"""Shipped template (file stem) -> (task, role of the object in that task)."""


@dataclass(frozen=True)
class BuiltTemplate:
    """A template built on a rendered scene, with where its keypoints came from."""

    template: KnowledgeTemplate
    kind: str
    """"named" or "fps" (see the module docstring)."""
    indices: np.ndarray
    """(K,) int64 indices of the keypoints in the scene's cloud."""


def template_scene(task: str, extractor, seed: int = TEMPLATE_SEED, rng_seed: int = 0):
    """(env, scene): the seen instance of ``task`` reset to ``seed``, rendered and lifted with ``extractor``."""
    from kdil_studio.bench.scenes import render_scene, reset_scene
    from kdil_studio.sim.world import SimEnv

    env = SimEnv(task, render=True)
    reset_scene(env, seed)
    scene = render_scene(env, extractor, np.random.default_rng([rng_seed, seed]), seed=seed)
    return env, scene


def semantic_parts(instance, names: list[str]) -> list[str]:
    """The simulator's part (one of ``instance.part_names``) that each named keypoint lies on."""
    points, all_names = instance.keypoint_array()
    one_hot = instance.part_coordinates(points)[:, :len(instance.part_names)]
    part = {n: instance.part_names[int(np.argmax(row))] for n, row in zip(all_names, one_hot)}
    return [part[n] for n in names]


def named_indices(env, scene, role_index: int) -> tuple[np.ndarray, list[str]]:
    """Cloud indices and names of the visible semantic keypoints of object ``role_index``."""
    role = env.roles[role_index]
    kp, names = env.keypoints_gt()
    obj_idx = np.flatnonzero(scene.object_index == role_index)
    picked, picked_names = [], []
    if obj_idx.size == 0:
        return np.zeros(0, dtype=np.int64), []
    pts = scene.exact_points[obj_idx]
    for p, name in zip(kp, names):
        if not name.startswith(role + "/"):
            continue
        d = np.linalg.norm(pts - p, axis=1)
        j = int(np.argmin(d))
        if d[j] <= VISIBLE_RADIUS_M and int(obj_idx[j]) not in picked:
            picked.append(int(obj_idx[j]))
            picked_names.append(name.split("/", 1)[1])
    return np.array(picked, dtype=np.int64), picked_names


def build_template(
    env, scene, role_index: int, backend: FeatureBackend, kind: str = "auto", k: int = FPS_K, seed: int = 0,
    name: str | None = None,
) -> BuiltTemplate:
    """A template of object ``role_index`` of ``scene``: ``kind`` "named", "fps" or "auto".

    "auto" is "named" where at least :data:`NAMED_MIN_VISIBLE` semantic keypoints are
    visible, else "fps". "named" with too few visible keypoints raises InputError.
    """
    category = env.objects[role_index].category
    if kind not in ("auto", "named", "fps"):
        raise InputError(f"template kind must be auto, named or fps, got {kind!r}")
    idx, names = named_indices(env, scene, role_index) if kind in ("auto", "named") else (None, None)
    if kind == "named" and len(idx) < NAMED_MIN_VISIBLE:
        raise InputError(f"only {len(idx)} semantic keypoints of {category} are visible; need {NAMED_MIN_VISIBLE}")
    if kind == "fps" or (kind == "auto" and len(idx) < NAMED_MIN_VISIBLE):
        kind = "fps"
        idx = sample_keypoints(scene.cloud, k, mask=scene.object_index == role_index, seed=seed)
        names = None
    else:
        kind = "named"
    parts = semantic_parts(env.objects[role_index], names) if kind == "named" and category in PART_OBJECTS else None
    template = template_from_cloud(
        scene.cloud, idx, name=name or f"{category}-{kind}", category=category, backend=backend,
        provenance=Provenance.now(), names=names, parts=parts,
    )
    return BuiltTemplate(template=template, kind=kind, indices=np.asarray(idx, dtype=np.int64))


def located_features(scene, indices: np.ndarray, others, role_index: int) -> list[list[np.ndarray]]:
    """Per keypoint at cloud index ``indices[k]`` of ``scene``, the (D,) features of the same
    point of object ``role_index`` in each scene of ``others`` (the same model in other layouts)
    that sees it: the object's cloud point of the same body nearest the keypoint's body-frame
    point, within :data:`VISIBLE_RADIUS_M` (a drawer's tray point is found wherever the tray slid)."""
    local = scene.body_frame_points()[indices]
    body = scene.body[indices]
    found: list[list[np.ndarray]] = [[] for _ in indices]
    for other in others:
        points = other.body_frame_points()
        on = other.object_index == role_index
        of_body = {b: np.flatnonzero(on & (other.body == b)) for b in np.unique(body)}
        for k, (b, p) in enumerate(zip(body, local)):
            candidates = of_body[b]
            if candidates.size == 0:
                continue
            d = np.linalg.norm(points[candidates] - p, axis=1)
            j = int(np.argmin(d))
            if d[j] <= VISIBLE_RADIUS_M:
                found[k].append(other.cloud.features[candidates[j]])
    return found


def build_shipped_templates(
    out_dir: Path | None = None, backend: str = "kdil-dense", weights: Path | None = None, seed: int = 0,
    views: int = SHIPPED_VIEWS,
) -> dict[str, dict]:
    """Build and write ``<out_dir>/<object>.json`` for every object of :data:`OBJECTS`.

    Args:
        out_dir: folder of the template files (created); default
            :data:`kdil_studio.template.packaged.SHIPPED_DIR`.
        backend: feature backend registry name.
        weights: the backend's weights, or None for its shipped ones.
        seed: seed of the FPS first pick and of the depth noise.
        views: layouts each keypoint's feature averages (1: the template scene's alone).

    Returns:
        object -> {"path", "kind" ("named" | "fps"), "keypoints" (names), "views" (per keypoint)}.
    """
    if not 1 <= views <= MAX_VIEWS:
        raise InputError(f"views must be in [1, {MAX_VIEWS}], got {views}")
    from kdil_studio.features.registry import get_extractor

    from kdil_studio.template.packaged import SHIPPED_DIR

    extractor = get_extractor(backend, weights=weights)
    out_dir = SHIPPED_DIR if out_dir is None else Path(out_dir)
    report: dict[str, dict] = {}
    scenes: dict[str, tuple] = {}
    for stem, (task, role) in OBJECTS.items():
        if task not in scenes:
            env, scene = template_scene(task, extractor, TEMPLATE_SEED, rng_seed=seed)
            others = []
            for i in range(1, views):
                other_env, other = template_scene(task, extractor, TEMPLATE_SEED + i, rng_seed=seed)
                other_env.close()
                others.append(other)
            scenes[task] = (env, scene, others)
        env, scene, others = scenes[task]
        role_index = env.roles.index(role)
        built = build_template(env, scene, role_index, extractor.backend(), kind="auto", seed=seed)
        # named "<category>-<kind>"; the category is the stem
        template = built.template.with_views(located_features(scene, built.indices, others, role_index))
        path = out_dir / f"{stem}.json"
        template.save(path)
        KnowledgeTemplate.load(path)  # what we ship must read back
        report[stem] = {"path": str(path), "kind": built.kind, "keypoints": template.names,
                        "views": [kp.views for kp in template.keypoints]}
    for env, _, _ in scenes.values():
        env.close()
    return report
