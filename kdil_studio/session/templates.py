"""A session's knowledge templates: ``sessions/<name>/templates/<role>.json``, one per object role.

These files are what matching, training, "Match all" and the Train tab use (``train
--templates DIR`` points elsewhere). The studio writes a role's file from its draft
(``session.json``'s ``templates``) after every edit (:func:`write_draft`): validated,
atomically, and byte-stable (the same draft always gives the same bytes, so the file's
sha256, :func:`file_hash`, changes exactly when the template does). A draft with fewer
than :data:`~kdil_studio.template.model.MIN_KEYPOINTS` keypoints has no file, so a
training run that needs the role is refused, naming it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.template.model import (MIN_KEYPOINTS, FeatureBackend, Keypoint, KnowledgeTemplate, Provenance,
                                        json_floats, mean_feature, same_points)

DIR_NAME = "templates"
"""The templates folder inside a session folder."""
EPOCH = "1970-01-01T00:00:00+00:00"
"""Creation time of a template whose draft recorded none (drafts from before it was recorded)."""


def template_path(templates_dir: str | Path, role: str) -> Path:
    """``<templates_dir>/<role>.json``."""
    return Path(templates_dir) / f"{role}.json"


def file_hash(path: str | Path) -> str:
    """``sha256:<hex>`` of a file's bytes."""
    return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_templates(templates_dir: str | Path, roles: Sequence[str]) -> list[KnowledgeTemplate]:
    """One validated template per role, ``<templates_dir>/<role>.json``, in roles order.

    Raises:
        NotFoundError: a role has no template file (the message names the role).
        FormatError: a file is not a valid template, or its category is not its role.
    """
    out = []
    for role in roles:
        path = template_path(templates_dir, role)
        if not path.is_file():
            raise NotFoundError(f"role {role!r} has no template ({path} does not exist): annotate it in the studio "
                                "(at least 3 keypoints) or start it from a shipped template")
        template = KnowledgeTemplate.load(path)
        if template.category != role:
            raise FormatError(f"{path}: its category is {template.category!r}, not the role {role!r}")
        out.append(template)
    return out


def template_hashes(templates_dir: str | Path, roles: Sequence[str]) -> dict[str, str]:
    """Role -> :func:`file_hash` of its template file (the files must exist)."""
    return {role: file_hash(template_path(templates_dir, role)) for role in roles}


def draft_views(kp: dict[str, Any]) -> int:
    """How many observations a draft keypoint's template feature averages (:func:`draft_feature`)."""
    return int(kp.get("prior_views", 1)) + len(kp.get("views") or [])


def draft_feature(kp: dict[str, Any]) -> tuple[list[float], int]:
    """(feature, views) of a draft keypoint: its own feature, counted ``prior_views`` times (a
    keypoint started from a template file whose feature already averaged that many), averaged
    with the features of its ``views`` (the same point clicked on other frames) by
    :func:`~kdil_studio.template.model.mean_feature`; unchanged without views."""
    views = kp.get("views") or []
    if not views:
        return kp["feature"], draft_views(kp)
    rows = [kp["feature"], *(v["feature"] for v in views)]
    weights = [int(kp.get("prior_views", 1))] + [1] * len(views)
    return mean_feature(rows, weights).tolist(), draft_views(kp)


def draft_template(draft: dict[str, Any], role: str, session: str | None) -> KnowledgeTemplate:
    """The template a studio draft describes (category ``role``; features by :func:`draft_feature`).

    Raises:
        InputError: the draft has fewer than 3 keypoints (matching needs a similarity transform).
    """
    kps = draft["keypoints"]
    if len(kps) < MIN_KEYPOINTS:
        raise InputError(f"template {draft['name']!r} ({role}) has {len(kps)} keypoints; click on the object or "
                         f"press Sample (matching needs at least {MIN_KEYPOINTS})")
    src = draft.get("source") or {}
    keypoints = tuple(
        Keypoint(name=kp["name"], position=kp["position"], feature=feature, views=views,
                 pixel=None if kp.get("pixel") is None else tuple(kp["pixel"]), camera=kp.get("camera"),
                 part=kp.get("part"))
        for kp, (feature, views) in ((kp, draft_feature(kp)) for kp in kps))
    return KnowledgeTemplate(
        name=draft["name"], category=role, backend=FeatureBackend(**draft["backend"]), keypoints=keypoints,
        provenance=Provenance(session=session, episode=src.get("episode"), frame=src.get("frame"),
                              created=src.get("created", EPOCH)),
        surface=None if draft.get("surface") is None else np.asarray(draft["surface"], dtype=np.float32))


def write_draft(templates_dir: str | Path, role: str, draft: dict[str, Any], session: str | None) -> Path | None:
    """Write ``<templates_dir>/<role>.json`` from a draft (validated by reading it back); returns
    the path, or None (and removes the file) when the draft has too few keypoints to be a template."""
    path = template_path(templates_dir, role)
    if len(draft["keypoints"]) < MIN_KEYPOINTS:
        path.unlink(missing_ok=True)
        return None
    draft_template(draft, role, session).save(path)
    KnowledgeTemplate.load(path)
    return path


def draft_from_template(template: KnowledgeTemplate, label: str) -> dict[str, Any]:
    """A studio draft holding ``template``'s keypoints; its source ``{"template": label}`` marks it
    as made elsewhere (its keypoints can be renamed, reordered, deleted and given views, not moved
    or added to). A keypoint whose feature averages several views keeps the count as ``prior_views``."""
    return {
        "name": template.name,
        "source": {"template": label, "created": template.provenance.created},
        "backend": {"name": template.backend.name, "dim": template.backend.dim,
                    "weights_hash": template.backend.weights_hash},
        "keypoints": [{"name": kp.name, "position": [float(x) for x in kp.position],
                       "feature": json_floats(kp.feature),
                       "pixel": None if kp.pixel is None else list(kp.pixel), "camera": kp.camera, "point": None,
                       **({} if kp.part is None else {"part": kp.part}),
                       **({} if kp.views == 1 else {"prior_views": kp.views})}
                      for kp in template.keypoints],
        **({} if template.surface is None else {"surface": [json_floats(p) for p in template.surface]}),
    }


def same_template(draft: dict[str, Any], path: str | Path) -> bool:
    """Whether the template file at ``path`` holds the draft's keypoints (names, positions, parts, and
    features and views by :func:`draft_feature`) and its surface."""
    try:
        template = KnowledgeTemplate.load(path)
    except (FormatError, NotFoundError):
        return False
    kps = draft["keypoints"]
    return template.name == draft["name"] and same_points(draft.get("surface"), template.surface) \
        and len(kps) == len(template.keypoints) and all(
        kp["name"] == t.name and kp.get("part") == t.part and views == t.views
        and [float(x) for x in t.position] == [float(x) for x in kp["position"]]
        and len(feature) == len(t.feature)
        and all(abs(float(a) - float(b)) <= 1e-6 for a, b in zip(feature, t.feature))
        for kp, t, (feature, views) in ((kp, t, draft_feature(kp)) for kp, t in zip(kps, template.keypoints)))
