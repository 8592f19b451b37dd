"""``kdil-studio bench matching``: matching accuracy on unseen instances (paper, Table IV).

Per category (mug, tool, drawer) two templates are built once on the *seen* instance in
the layout of :data:`~kdil_studio.bench.shipped_templates.TEMPLATE_SEED` (the shipped templates'
scene): a hand-named one (the instance's visible semantic keypoints) and an FPS one
(K = 12), both with :func:`kdil_studio.bench.shipped_templates.build_template`. They are matched on
``n_scenes`` scenes of the *unseen* instances (cycled), each a random reset layout (full yaw
for mug and tool, the drawer facing the robot ±20° and opened 0-5 cm), both cameras fused,
depth noise on, once with the table left in the cloud and once with it removed
(:mod:`kdil_studio.bench.scenes`).

Ground truth: a template keypoint's part coordinate is read on the seen instance at the
keypoint's source pixel (noise-free render); its position on a target instance is the
nearest part coordinate on the target's surface atlas, moved by the scene's pose of its
body (:class:`~kdil_studio.bench.scenes.SurfaceAtlas`). Error: L2 distance of the matched to
the true keypoint; "matched": error < 3 cm (the paper's definition).

Backends: the named feature backend (kdil-dense by default) and ``oracle`` (part coordinates
as features, :func:`~kdil_studio.bench.scenes.oracle_features`): the upper bound that the
matching itself allows. Methods: top1, coarse, coarse+fine (the paper's method).
The real-scan protocol of :mod:`kdil_studio.bench.scans` adds rows ``scan:<folder>``.
"""

from __future__ import annotations

import functools
import resource
import time
from collections.abc import Callable
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from kdil_studio.bench.scenes import (
    DRAWER_MAX_OPEN_M, EvalScene, SurfaceAtlas, build_atlas, oracle_features, render_scene, reset_scene,
)
from kdil_studio.errors import InputError
from kdil_studio.fanout import RaySpec, Retry, cluster_cpus, ordered_map
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.pipeline import match
from kdil_studio.template.model import FeatureBackend, KnowledgeTemplate
from kdil_studio.template.packaged import SHIPPED_DIR
from kdil_studio.bench.shipped_templates import TEMPLATE_SEED, build_template
from kdil_studio.bench.tally import GROUPS, MATCHED_CM, Tally

if TYPE_CHECKING:
    from kdil_studio.sim.world import SimEnv

CATEGORIES = ("mug", "tool", "drawer")
"""Categories with unseen instances (coaster and holder have one instance each)."""
N_SCENES = 100
"""Scenes per category in a full run (issue: ≥ 100)."""
N_SCENES_QUICK = 6
"""Scenes per category with ``--quick``."""
METHODS = (("top1", "top1"), ("coarse", "coarse"), ("fine", "coarse+fine"))
"""(pipeline method, row label)."""
HIDDEN_M = 0.01
"""A keypoint is hidden in a scene when no cloud point lies this close to its true position:
only the coarse fit can place it (fine matching searches the visible cloud)."""
GOAL = {"mean_error_cm": 1.5, "matched_rate": 0.9}
"""Issue goal for kdil-dense coarse+fine, unseen instances, table in, every category."""
ORACLE = "oracle"
"""Backend label of the oracle-feature rows."""
SCENE_SEED0 = 1000
"""Reset seed of the first evaluation scene (template scenes use TEMPLATE_SEED)."""


def keypoint_parts(template: KnowledgeTemplate, env, scene: EvalScene, role_index: int) -> np.ndarray:
    """(K, C) float32 part coordinates of the template's keypoints on the scene's object.

    Read at each keypoint's source pixel in the noise-free render, so the template must
    have been made on ``scene`` (checked: the keypoint lies within 2 cm of that point).
    """
    obj = env.objects[role_index]
    out = []
    for kp in template.keypoints:
        if kp.pixel is None:
            raise InputError(f"template keypoint {kp.name} has no source pixel; ground truth needs one")
        p, geom = scene.exact_at(kp.camera, kp.pixel)
        if geom < 0 or env.geom_object[geom] != role_index:
            raise InputError(f"template keypoint {kp.name}: its pixel does not see {env.roles[role_index]}")
        if np.linalg.norm(p - kp.position) > 0.02:
            raise InputError(f"template keypoint {kp.name} is not on this scene (2 cm check); wrong template scene")
        body = int(env.model.geom_bodyid[geom])
        T = scene.body_poses[body]
        out.append(T[:3, :3].T @ (p - T[:3, 3]))
    return obj.part_coordinates(np.array(out))


def oracle_template(template: KnowledgeTemplate, parts: np.ndarray) -> KnowledgeTemplate:
    """The template with its features replaced by oracle features ``[0, part coordinates]``."""
    feats = np.concatenate([np.zeros((len(parts), 1), np.float32), parts], axis=1)
    backend = FeatureBackend(ORACLE, feats.shape[1], "")
    kps = tuple(dataclasses.replace(k, feature=f) for k, f in zip(template.keypoints, feats))
    return KnowledgeTemplate(name=template.name + "-oracle", category=template.category, backend=backend,
                             keypoints=kps, provenance=template.provenance)


ROW_FIELDS = ("category", "backend", "template", "method", "table")


def opening_bin(opening_m: float) -> str:
    """The 1 cm bin of a drawer opening (metres) as ``"lo-hi"`` in cm; the last bin of
    :data:`~kdil_studio.bench.scenes.DRAWER_MAX_OPEN_M` holds its upper end."""
    last = round(DRAWER_MAX_OPEN_M * 100) - 1
    lo = min(max(int(opening_m * 100), 0), last)
    return f"{lo}-{lo + 1}"


def hidden_keypoints(truth: np.ndarray, cloud_points: np.ndarray) -> np.ndarray:
    """(K,) bool: true keypoint positions (K, 3) farther than :data:`HIDDEN_M` from every
    cloud point (N, 3), i.e. on surfaces the cameras did not see (or cut by the voxel grid)."""
    gap = torch.cdist(torch.from_numpy(np.asarray(truth, np.float32)),
                      torch.from_numpy(np.asarray(cloud_points, np.float32))).min(dim=1).values
    return (gap > HIDDEN_M).numpy()


def match_all(tally: Tally, category: str, backend_name: str, templates: dict[str, KnowledgeTemplate],
              truths: dict[str, np.ndarray], scene: EvalScene, params: MatchParams, seed: int,
              tables: tuple[str, ...] = ("in", "removed"), groups: dict[str, str] | None = None,
              results: dict | None = None) -> None:
    """Match every template by every method on ``scene`` with the table in and/or removed; tally
    errors (also under the scene's ``groups``, see :meth:`Tally.add`, and per keypoint with its
    hidden flag); ``results``, when given, receives each MatchResult under (table, template, method label)."""
    hidden = {tname: hidden_keypoints(truths[tname], scene.cloud.points) for tname in templates}
    for table in tables:
        s = scene if table == "in" else scene.without_table()
        for tname, template in templates.items():
            for method, label in METHODS:
                result = match(template, s.cloud, method=method, params=params, seed=seed)
                err = np.linalg.norm(result.positions - truths[tname], axis=1)
                if results is not None:
                    results[(table, tname, label)] = result
                tally.add((category, backend_name, tname, label, table), err, result.timings_ms["total"], groups,
                          hidden=hidden[tname], names=template.names)


def run_category(
    category: str, extractor, n_scenes: int, seed: int = 0, params: MatchParams = MatchParams(),
    tally: Tally | None = None, echo: Callable[[str], None] = lambda s: None,
    templates_dir: Path | None = None, ray: RaySpec | None = None,
) -> tuple[Tally, dict]:
    """All scenes of one category; returns the tally and the templates' description. With
    ``ray``, one Ray task per scene (:class:`SceneJob`); the tally is the serial one's but for
    the timings (each match's ms is its worker's wall time)."""
    from kdil_studio.sim.objects.registry import list_instances
    from kdil_studio.bench.shipped_templates import template_scene

    tally = tally or Tally()
    backend = extractor.backend()
    env_seen, tscene = template_scene(category, extractor, TEMPLATE_SEED, rng_seed=seed)
    role = env_seen.roles.index(category)
    templates: dict[str, KnowledgeTemplate] = {}
    for kind in ("named", "fps"):
        try:
            templates[kind] = build_template(env_seen, tscene, role, backend, kind=kind, seed=seed).template
        except InputError as exc:
            echo(f"{category}: no {kind} template ({exc})")
    if templates_dir is not None:
        path = Path(templates_dir) / f"{category}.json"
        if path.is_file():
            shipped = KnowledgeTemplate.load(path)
            if shipped.backend == backend:
                templates["shipped"] = shipped
            else:
                echo(f"{path}: made with another backend ({shipped.backend.weights_hash[:15]}…); not used")
    parts = {k: keypoint_parts(t, env_seen, tscene, role) for k, t in templates.items()}
    oracles = {k: oracle_template(t, parts[k]) for k, t in templates.items()}
    env_seen.close()
    info = {k: {"name": t.name, "k": len(t.keypoints), "keypoints": t.names} for k, t in templates.items()}

    job = SceneJob(category, extractor, templates, oracles, parts, params, seed,
                   tuple(list_instances(category)["unseen"]))
    envs: dict[str, tuple[SimEnv, SurfaceAtlas]] = {}

    def here(j: int) -> tuple[_Calls, str]:
        inst = job.instance(j)
        if inst not in envs:
            envs[inst] = _world(category, inst)
        return job.scene(*envs[inst], j), inst

    def on_retry(retry: Retry) -> None:
        echo(f"{category}: scene {retry.index + 1}: its Ray worker died; done at attempt {retry.attempts}")

    try:
        for j, (calls, inst) in enumerate(ordered_map(job if ray is not None else here, range(n_scenes), ray=ray,
                                                      on_retry=on_retry)):
            calls.replay(tally)
            echo(f"{category}: scene {j + 1}/{n_scenes} ({inst})")
    finally:
        for env, _ in envs.values():
            env.close()
    return tally, info


class _Calls:
    """Stands in for a :class:`Tally` where a scene is matched (a Ray worker): records its
    :meth:`Tally.add` calls for the driver to replay into the real tally, in scene order."""

    def __init__(self) -> None:
        self.calls: list[tuple[tuple, dict]] = []

    def add(self, *args, **kwargs) -> None:
        self.calls.append((args, kwargs))

    def replay(self, tally: Tally) -> None:
        for args, kwargs in self.calls:
            tally.add(*args, **kwargs)


def _world(category: str, instance: str) -> tuple[SimEnv, SurfaceAtlas]:
    """A rendering world of ``instance`` and its surface atlas of the ``category`` body."""
    from kdil_studio.sim.world import SimEnv

    env = SimEnv(category, instance, render=True)
    return env, build_atlas(env, env.roles.index(category))


@functools.lru_cache(maxsize=4)
def _worker_world(category: str, instance: str) -> tuple[SimEnv, SurfaceAtlas]:
    """:func:`_world`, kept by a Ray worker for its next scenes of that instance."""
    return _world(category, instance)


@dataclass(frozen=True)
class SceneJob:
    """One category's evaluation settings, picklable: called on a scene index ``j`` (in a Ray
    worker) it matches scene ``j`` there; returns its tally calls and its instance."""

    category: str
    extractor: Any
    templates: dict[str, KnowledgeTemplate]
    oracles: dict[str, KnowledgeTemplate]
    parts: dict[str, np.ndarray]
    """Template name -> (K, 3) part coordinates of its keypoints."""
    params: MatchParams
    seed: int
    unseen: tuple[str, ...]

    def instance(self, j: int) -> str:
        """The unseen instance of scene ``j`` (cycled)."""
        return self.unseen[j % len(self.unseen)]

    def __call__(self, j: int) -> tuple[_Calls, str]:
        inst = self.instance(j)
        return self.scene(*_worker_world(self.category, inst), j), inst

    def scene(self, env: SimEnv, atlas: SurfaceAtlas, j: int) -> _Calls:
        """Reset ``env`` to scene ``j``, render it, match every template by every method (and the
        oracles on oracle features); the tally calls of that scene."""
        calls, category, backend = _Calls(), self.category, self.extractor.backend()
        scene_seed = SCENE_SEED0 + j
        reset_scene(env, scene_seed)
        groups = {"instance": self.instance(j)}
        if category == "drawer":
            groups["opening_cm"] = opening_bin(env.drawer_opening())
        scene = render_scene(env, self.extractor, np.random.default_rng([self.seed, scene_seed]), seed=scene_seed)
        truths = {k: atlas.world(q, scene.body_poses) for k, q in self.parts.items()}
        match_all(calls, category, backend.name, self.templates, truths, scene, self.params, seed=scene_seed,
                  groups=groups)
        oscene = scene.with_features(oracle_features(env, scene, env.roles.index(category)))
        # oracle features put the table at distance √2 from every keypoint: removing it changes nothing
        match_all(calls, category, ORACLE, self.oracles, truths, oscene, self.params, seed=scene_seed,
                  tables=("in",), groups=groups)
        return calls


def run(
    quick: bool = False,
    backend: str = "kdil-dense",
    weights: Path | None = None,
    n_scenes: int | None = None,
    seed: int = 0,
    categories: tuple[str, ...] = CATEGORIES,
    scans: bool = True,
    templates_dir: Path | None = SHIPPED_DIR,
    renderer: str = "mujoco",
    scan_poses: int | None = None,
    echo: Callable[[str], None] = lambda s: None,
    ray: RaySpec | None = None,
) -> dict:
    """The whole benchmark: ``{"rows": [...], "instance_rows": [...], "opening_rows": [...], "keypoint_rows": [...],
    "goal": {...}, "settings": {...}, "notes": [...]}``.

    Rows have ``category, backend, template, method, table, mean_error_cm,
    median_error_cm, matched_rate, median_ms, n_scenes, n_keypoints`` and the share of
    hidden keypoints (:func:`hidden_keypoints`) with the error of the visible ones
    (``hidden_rate, visible_mean_error_cm, visible_matched_rate``); instance rows split
    the simulated categories' rows by unseen instance (``instance, mean_error_cm,
    matched_rate, n_scenes``) and keypoint rows by template keypoint (``keypoint,
    mean_error_cm, matched_rate, hidden_rate, n_scenes``), so a miss can be traced to the
    instance and the keypoints that cause it; opening rows split the drawer's rows by how
    far its tray is open (``opening_cm``, :func:`opening_bin`; same fields as instance rows).
    ``scan_poses`` overrides the poses per scan; ``renderer`` picks the scan renderings (:data:`~kdil_studio.bench.scans.RENDERER_SETS`:
    mujoco, raycast or all); the simulated categories are MuJoCo's.

    With ``ray`` the simulated scenes are matched one Ray task each (:func:`run_category`;
    the scans stay here); ``wall_s`` and ``"ray"`` (the cluster's address and CPUs, or None) say
    what the run took and where.
    """
    from kdil_studio.bench import scans as scan_bench
    from kdil_studio.features.registry import get_extractor

    if renderer not in scan_bench.RENDERER_SETS:
        raise InputError(f"unknown renderer {renderer!r}; use one of {', '.join(scan_bench.RENDERER_SETS)}")
    extractor = get_extractor(backend, weights=weights)
    n = n_scenes if n_scenes is not None else (N_SCENES_QUICK if quick else N_SCENES)
    start = time.perf_counter()
    tally = Tally()
    templates = {}
    for category in categories:
        _, templates[category] = run_category(category, extractor, n, seed=seed, tally=tally, echo=echo,
                                              templates_dir=templates_dir, ray=ray)
    rows = tally.rows(ROW_FIELDS)
    notes = []
    scan_info = None
    if scans:
        if scan_bench.meshes_root() is None:
            msg = f"scan rows skipped: no meshes at {scan_bench.MESHES_DIR}"
            echo(msg)
            notes.append(msg)
        else:
            scan_rows, scan_info = scan_bench.run(extractor, quick=quick, seed=seed, echo=echo, n_poses=scan_poses,
                                                  renderings=scan_bench.RENDERER_SETS[renderer])
            rows += scan_rows
    goal = {}
    for category in categories:
        for tname in templates[category]:
            r = _find(rows, category=category, backend=extractor.backend().name, template=tname,
                      method="coarse+fine", table="in")
            if r is not None:
                goal[f"{category}/{tname}"] = bool(r["mean_error_cm"] <= GOAL["mean_error_cm"]
                                                   and r["matched_rate"] >= GOAL["matched_rate"])
    return {
        "rows": rows,
        "instance_rows": tally.group_rows(ROW_FIELDS, "instance"),
        "opening_rows": tally.group_rows(ROW_FIELDS, "opening_cm"),
        "keypoint_rows": tally.keypoint_rows(ROW_FIELDS),
        "goal": {"target": GOAL, "met": goal},
        "templates": templates,
        "scans": scan_info,
        "settings": {"backend": extractor.backend().name, "weights_hash": extractor.backend().weights_hash,
                     "n_scenes": n, "quick": quick, "seed": seed, "template_seed": TEMPLATE_SEED,
                     "matched_cm": MATCHED_CM},
        "notes": notes,
        "wall_s": time.perf_counter() - start,
        "ray": None if ray is None else {"address": ray.address, "cpus": cluster_cpus(ray)},
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "threads": torch.get_num_threads(),
    }


def _breakdown(rows: list[dict], title: str, cell: Callable[[dict], str]) -> list[str]:
    """Lines of a breakdown (:meth:`Tally.group_rows`) of the coarse+fine, table-in rows: a blank
    line and ``title``, then one line per (category, backend, template) with ``cell`` of each
    of its rows, in the order given; nothing when there are none."""
    cells: dict[tuple, list[str]] = {}
    for r in rows:
        if r["method"] == "coarse+fine" and r["table"] == "in":
            cells.setdefault((r["category"], r["backend"], r["template"]), []).append(cell(r))
    if not cells:
        return []
    return ["\n" + title] + [f"- {cat} | {backend} | {tname}: " + ", ".join(c) for (cat, backend, tname), c in cells.items()]


def _find(rows: list[dict], **key) -> dict | None:
    for r in rows:
        if all(r.get(k) == v for k, v in key.items()):
            return r
    return None


def format_table(result: dict) -> str:
    """A markdown table: one line per (category, backend, template, table), methods side by side."""
    labels = [label for _, label in METHODS]
    header = "| category | backend | template | table | " + " | ".join(f"{m} cm / <3cm / ms" for m in labels) + " |"
    lines = [header, "|" + "---|" * (4 + len(labels))]
    groups: dict[tuple, dict[str, dict]] = {}
    for r in result["rows"]:
        groups.setdefault((r["category"], r["backend"], r["template"], r["table"]), {})[r["method"]] = r
    for (cat, backend, tname, table), by in groups.items():
        cells = []
        for m in labels:
            r = by.get(m)
            cells.append("-" if r is None else f"{r['mean_error_cm']:.2f} / {r['matched_rate']:.0%} / {r['median_ms']:.0f}")
        lines.append(f"| {cat} | {backend} | {tname} | {table} | " + " | ".join(cells) + " |")
    met = result["goal"]["met"]
    if met:
        t = result["goal"]["target"]
        lines.append(f"\ngoal (coarse+fine, table in: mean ≤ {t['mean_error_cm']} cm, matched ≥ {t['matched_rate']:.0%}): "
                     + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in met.items()))
    lines += _breakdown(result.get("instance_rows", []), "per unseen instance (coarse+fine, table in, cm / <3cm):",
                        lambda r: f"{r['instance']} {r['mean_error_cm']:.2f} / {r['matched_rate']:.0%}")
    lines += _breakdown(sorted(result.get("opening_rows", []), key=lambda r: float(r["opening_cm"].split("-")[0])),
                        "per drawer opening (coarse+fine, table in, cm / <3cm (scenes)):",
                        lambda r: f"{r['opening_cm']} cm {r['mean_error_cm']:.2f} / {r['matched_rate']:.0%} ({r['n_scenes']})")
    final = [r for r in result["rows"] if r["method"] == "coarse+fine" and r["table"] == "in"]
    if final:
        lines.append(f"\nhidden keypoints (true position > {100 * HIDDEN_M:.0f} cm from the cloud) and the visible ones "
                     "(coarse+fine, table in, cm / <3cm):")
        lines += [f"- {r['category']} | {r['backend']} | {r['template']}: hidden {r['hidden_rate']:.0%}"
                  + ("" if r["visible_mean_error_cm"] is None else
                     f", visible {r['visible_mean_error_cm']:.2f} / {r['visible_matched_rate']:.0%}") for r in final]
    by_kp: dict[tuple, list[str]] = {}
    for r in result.get("keypoint_rows", []):
        if r["method"] == "coarse+fine" and r["table"] == "in" and r["backend"] != ORACLE:
            by_kp.setdefault((r["category"], r["backend"], r["template"]), []).append(
                f"{r['keypoint']} {r['mean_error_cm']:.1f} / {r['matched_rate']:.0%}"
                + (f" (hidden {r['hidden_rate']:.0%})" if r["hidden_rate"] > 0 else ""))
    if by_kp:
        lines.append("\nper keypoint (coarse+fine, table in, cm / <3cm):")
        lines += [f"- {cat} | {backend} | {tname}: " + ", ".join(cells) for (cat, backend, tname), cells in by_kp.items()]
    handle = {cat: i["shipped_handle_on_handle"] for cat, i in (result.get("scans") or {}).items()
              if "shipped_handle_on_handle" in i}
    if handle:
        lines.append("\nshipped mug template on the scans: handle keypoints on the handle (table in):")
        lines += [f"- {cat}: " + ", ".join(f"{m} {v:.0%}" for m, v in rates.items()) for cat, rates in handle.items()]
    for note in result.get("notes", []):
        lines.append(note)
    where = "" if result.get("ray") is None else \
        f" (scenes on Ray, {result['ray']['address'] or 'local'}, {result['ray']['cpus']:g} CPUs; ms per worker)"
    lines.append(f"{result['settings']['n_scenes']} scenes per category; wall {result['wall_s']:.0f} s{where}; "
                 f"peak RSS {result['peak_rss_mb']:.0f} MB; torch threads {result['threads']}")
    return "\n".join(lines)
