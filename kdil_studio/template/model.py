"""The knowledge template (paper, "Category-Level Knowledge Template") and its file format.

A template is K semantic keypoints ``{(f_k, p_k)}`` of one object category, the
feature backend that produced the features, and where the keypoints came from.

File format (one JSON object, ``schema_version`` 1)::

    {"schema_version": 1, "name": "mug-v1", "category": "mug",
     "backend": {"name": "dinov2", "dim": 384, "weights_hash": "sha256:..."},
     "keypoints": [{"name": "kp00", "position": [x, y, z], "feature": [f_1, ..., f_D],
                    "pixel": [u, v] | null, "camera": 0 | null, "part": "rim", "views": 4}, ...],
     "provenance": {"session": "demo" | null, "episode": 3 | null, "frame": 0 | null,
                    "created": "2025-01-01T12:00:00+00:00"}}

``part`` is optional (absent means none; it is written only when set): keypoints that share
a part keep the template's rotation in fine matching but get a scale and translation of their
own (:func:`kdil_studio.matching.fine.refine_parts`), e.g. the rim and the handle of a mug,
which differ in proportion between instances. A part of one keypoint acts as none (a part's
scale needs two).

``surface`` is optional (absent means none): the object's surface in the template's frame,
``[[x, y, z], ...]`` in metres, at most :data:`MAX_SURFACE` points (the studio records the
object's points around the keypoints, :func:`kdil_studio.template.surface.object_surface`).
With it, fine matching of a template without parts aligns this surface to the cloud
(:mod:`kdil_studio.matching.surface`) instead of moving keypoints one by one: for a user's own
rigid object, the shape decides what a view-biased feature cannot.

``views`` is optional too (absent means 1, written only when above 1): how many observations of
the keypoint its feature is the mean of (:func:`mean_feature`), the source frame's and those of
the same point located in other frames (the studio's *Add view*, the shipped templates' other
layouts). A feature seen from one view carries that view's bias: the same 12 FPS keypoints of a
scanned mug matched in 20 other poses are 1.78 cm off with the pose-0 features and 1.16 cm with
the mean of two poses' (docs/appearance.md, section 5f).

Numbers are written with 9 significant digits, which round-trips float32 exactly.
Unknown fields are rejected, so a typo in a hand-edited file is reported, not ignored.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from kdil_studio.errors import BackendMismatchError, FormatError, InputError
from kdil_studio.geometry.cloud import SemanticCloud
from kdil_studio.io import atomic_write_json, read_json
from kdil_studio.names import NAME_RE, check_name

SCHEMA_VERSION = 1
"""The template file version this code writes and reads."""
MIN_KEYPOINTS = 3
"""Fewest keypoints: coarse matching fits a similarity transform, which needs 3."""
MAX_KEYPOINTS = 64
"""Most keypoints; the paper uses 3-20, the policy input grows as 3 K."""
MAX_TEXT = 64
"""Longest name, category, backend name or session name in a template file, characters."""
MAX_DIM = 4096
"""Largest feature dimension D."""
MAX_VIEWS = 64
"""Most observations one keypoint's feature may average."""
MAX_SURFACE = 4096
"""Most points of a template's ``surface``."""
MAX_INT = 10**9
"""Largest integer field (episode, frame, pixel, camera) a template file may hold."""
FLOAT32_MAX = 3.4028234e38


@dataclass(frozen=True)
class FeatureBackend:
    """The feature extractor a template's features come from; matching requires the same one."""

    name: str
    """Registry name of the extractor, e.g. ``"kdil-dense"`` or ``"dinov2"``."""
    dim: int
    """Feature dimension D."""
    weights_hash: str
    """Hash of the extractor's weights, e.g. ``"sha256:<hex>"``."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InputError("backend name must be a non-empty string")
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim < 1:
            raise InputError(f"backend dim must be a positive integer, got {self.dim!r}")
        if not isinstance(self.weights_hash, str):
            raise InputError("backend weights_hash must be a string")


@dataclass(frozen=True)
class Keypoint:
    """One semantic keypoint (f_k, p_k) and the pixel it was picked from.

    The arrays are stored as read-only float32 copies. Two keypoints are equal when
    all fields are equal (arrays compared element-wise).
    """

    name: str
    """Unique name within the template, e.g. ``"rim_front"``."""
    position: np.ndarray
    """(3,) float32 position in the robot base frame, metres."""
    feature: np.ndarray
    """(D,) float32 semantic feature."""
    pixel: tuple[int, int] | None = None
    """Source pixel (u = column, v = row), or None if the point had no pixel."""
    camera: int | None = None
    """Index of the source camera, or None if the point had no camera."""
    part: str | None = None
    """The part the keypoint belongs to (a :data:`kdil_studio.names.NAME_RE` name, e.g.
    ``"rim"``), or None; see the module docstring."""
    views: int = 1
    """Observations ``feature`` is the mean of, in [1, :data:`MAX_VIEWS`]; see the module docstring."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InputError("keypoint name must be a non-empty string")
        if isinstance(self.views, bool) or not isinstance(self.views, (int, np.integer)) \
                or not 1 <= self.views <= MAX_VIEWS:
            raise InputError(f"keypoint {self.name}: views must be an integer in [1, {MAX_VIEWS}], got {self.views!r}")
        object.__setattr__(self, "views", int(self.views))
        if self.part is not None:
            check_name(self.part, f"keypoint {self.name}: part")
        position = np.array(self.position, dtype=np.float32)
        feature = np.array(self.feature, dtype=np.float32)
        if position.shape != (3,):
            raise InputError(f"keypoint {self.name}: position must have shape (3,), got {position.shape}")
        if feature.ndim != 1 or feature.size == 0:
            raise InputError(f"keypoint {self.name}: feature must have shape (D,), got {feature.shape}")
        if not (np.isfinite(position).all() and np.isfinite(feature).all()):
            raise InputError(f"keypoint {self.name}: position and feature must be finite")
        if (self.pixel is None) != (self.camera is None):
            raise InputError(f"keypoint {self.name}: pixel and camera must both be set or both be None")
        position.flags.writeable = False
        feature.flags.writeable = False
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "feature", feature)
        if self.pixel is not None:
            object.__setattr__(self, "pixel", (int(self.pixel[0]), int(self.pixel[1])))
            object.__setattr__(self, "camera", int(self.camera))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Keypoint):
            return NotImplemented
        return (
            self.name == other.name
            and np.array_equal(self.position, other.position)
            and np.array_equal(self.feature, other.feature)
            and self.pixel == other.pixel
            and self.camera == other.camera
            and self.part == other.part
            and self.views == other.views
        )


@dataclass(frozen=True)
class Provenance:
    """Where a template came from."""

    session: str | None
    """Studio session name, or None."""
    episode: int | None
    """Episode index in the session's dataset, or None."""
    frame: int | None
    """Frame index within the episode, or None."""
    created: str
    """Creation time, ISO 8601 in UTC, e.g. ``"2025-01-01T12:00:00+00:00"``."""

    def __post_init__(self) -> None:
        problem = _utc_problem(self.created)
        if problem is not None:
            raise InputError(f"provenance created: {problem}")

    @staticmethod
    def now(session: str | None = None, episode: int | None = None, frame: int | None = None) -> Provenance:
        """A provenance stamped with the current UTC time (whole seconds)."""
        created = datetime.now(timezone.utc).isoformat(timespec="seconds")
        return Provenance(session=session, episode=episode, frame=frame, created=created)


@dataclass(frozen=True)
class KnowledgeTemplate:
    """A category-level knowledge template: K named keypoints with features from one backend.

    Invariants (checked on construction, :class:`InputError` otherwise): non-empty name
    and category, ``MIN_KEYPOINTS <= K <= MAX_KEYPOINTS``, unique keypoint names, every
    feature of length ``backend.dim``.
    """

    name: str
    """Template name, e.g. ``"mug-v1"``."""
    category: str
    """Object category, e.g. ``"mug"``."""
    backend: FeatureBackend
    """Feature backend of every keypoint feature."""
    keypoints: tuple[Keypoint, ...]
    """The K keypoints, in order; the order is the policy's input order."""
    provenance: Provenance
    """Where the template came from."""
    schema_version: int = SCHEMA_VERSION
    """File format version."""
    surface: np.ndarray | None = None
    """(S, 3) float32 points of the object's surface in the template's frame, metres, 3 <= S <=
    :data:`MAX_SURFACE` (stored read-only), or None; see the module docstring."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "keypoints", tuple(self.keypoints))
        problem = _invariant_problem(self.name, self.category, self.backend, self.keypoints)
        if problem is not None:
            raise InputError(problem)
        if self.schema_version != SCHEMA_VERSION:
            raise InputError(f"schema_version {self.schema_version} is not supported (expected {SCHEMA_VERSION})")
        if self.surface is not None:
            surface = np.array(self.surface, dtype=np.float32)
            if surface.ndim != 2 or surface.shape[1] != 3 or not 3 <= len(surface) <= MAX_SURFACE:
                raise InputError(f"surface: expected (S, 3) points with 3 <= S <= {MAX_SURFACE}, got shape {surface.shape}")
            if not np.isfinite(surface).all():
                raise InputError("surface: points must be finite")
            surface.flags.writeable = False
            object.__setattr__(self, "surface", surface)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, KnowledgeTemplate):
            return NotImplemented
        return (self.name, self.category, self.backend, self.keypoints, self.provenance, self.schema_version) == (
            other.name, other.category, other.backend, other.keypoints, other.provenance, other.schema_version
        ) and same_points(self.surface, other.surface)

    def with_surface(self, surface: np.ndarray | None) -> KnowledgeTemplate:
        """A copy with ``surface`` (S, 3) metres in the template's frame, or without one (None).

        Raises:
            InputError: not (S, 3) finite points with 3 <= S <= :data:`MAX_SURFACE`.
        """
        return dataclasses.replace(self, surface=surface)

    @property
    def positions(self) -> np.ndarray:
        """(K, 3) float32 keypoint positions in the robot base frame, metres."""
        return np.stack([kp.position for kp in self.keypoints])

    @property
    def features(self) -> np.ndarray:
        """(K, D) float32 keypoint features."""
        return np.stack([kp.feature for kp in self.keypoints])

    @property
    def names(self) -> list[str]:
        """The K keypoint names, in order."""
        return [kp.name for kp in self.keypoints]

    @property
    def parts(self) -> dict[str, np.ndarray]:
        """Part name -> (n,) int64 indices of its keypoints, in order of first appearance; empty
        when no keypoint declares a part."""
        parts: dict[str, list[int]] = {}
        for i, kp in enumerate(self.keypoints):
            if kp.part is not None:
                parts.setdefault(kp.part, []).append(i)
        return {name: np.asarray(idx, dtype=np.int64) for name, idx in parts.items()}

    def with_part(self, part: str | None, keypoints: Sequence[str]) -> KnowledgeTemplate:
        """A copy with the named keypoints put in ``part`` (None: in no part).

        Raises:
            InputError: an unknown keypoint name or an invalid part name.
        """
        unknown = sorted(set(keypoints) - set(self.names))
        if unknown:
            raise InputError(f"template {self.name} has no keypoint {', '.join(unknown)}; "
                             f"its keypoints are {', '.join(self.names)}")
        chosen = set(keypoints)
        changed = tuple(dataclasses.replace(kp, part=part) if kp.name in chosen else kp for kp in self.keypoints)
        return dataclasses.replace(self, keypoints=changed)

    def with_views(self, observations: Sequence[Sequence[np.ndarray]]) -> KnowledgeTemplate:
        """A copy whose keypoint k's feature is the :func:`mean_feature` of its own (weighted by its
        ``views``) and the (D,) features ``observations[k]`` of the same point in other frames,
        ``views`` counting them all.

        Raises:
            InputError: not one list per keypoint, a feature of the wrong length, or more than
                :data:`MAX_VIEWS` views.
        """
        if len(observations) != len(self.keypoints):
            raise InputError(f"got observations for {len(observations)} keypoints; template {self.name} has "
                             f"{len(self.keypoints)}")
        out = []
        for kp, extra in zip(self.keypoints, observations):
            if not len(extra):
                out.append(kp)
                continue
            extra = [np.asarray(f, dtype=np.float32) for f in extra]
            if any(f.shape != kp.feature.shape for f in extra):
                raise InputError(f"keypoint {kp.name}: an observation's feature is not of dimension {self.backend.dim}")
            views = kp.views + len(extra)
            feature = mean_feature(np.stack([kp.feature, *extra]), [kp.views] + [1] * len(extra))
            out.append(dataclasses.replace(kp, feature=feature, views=views))
        return dataclasses.replace(self, keypoints=tuple(out))

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready dict of the file format (see the module docstring)."""
        return {
            "schema_version": self.schema_version,
            "name": self.name,
            "category": self.category,
            "backend": {
                "name": self.backend.name,
                "dim": self.backend.dim,
                "weights_hash": self.backend.weights_hash,
            },
            "keypoints": [
                {
                    "name": kp.name,
                    "position": json_floats(kp.position),
                    "feature": json_floats(kp.feature),
                    "pixel": None if kp.pixel is None else list(kp.pixel),
                    "camera": kp.camera,
                    **({} if kp.part is None else {"part": kp.part}),
                    **({} if kp.views == 1 else {"views": kp.views}),
                }
                for kp in self.keypoints
            ],
            "provenance": {
                "session": self.provenance.session,
                "episode": self.provenance.episode,
                "frame": self.provenance.frame,
                "created": self.provenance.created,
            },
            **({} if self.surface is None else {"surface": [json_floats(p) for p in self.surface]}),
        }

    @staticmethod
    def from_dict(d: object) -> KnowledgeTemplate:
        """Parse and validate a template dict.

        Raises:
            FormatError: a field is missing, unknown, of the wrong type or value; the
                message starts with the field's path, e.g. ``keypoints[3].feature``.
        """
        root = _Object(d, "template")
        version = root.integer("schema_version")
        if version != SCHEMA_VERSION:
            raise FormatError(
                f"schema_version: {version} is not supported (this kdil-studio reads {SCHEMA_VERSION}); "
                "upgrade kdil-studio or re-create the template"
            )
        backend_obj = root.object("backend")
        dim = backend_obj.integer("dim", minimum=1)
        if dim > MAX_DIM:
            raise FormatError(f"backend.dim: must be <= {MAX_DIM}, got {dim}")
        backend = FeatureBackend(name=backend_obj.text("name"), dim=dim,
                                 weights_hash=backend_obj.text("weights_hash", allow_empty=True, max_len=200))
        backend_obj.no_extra({"name", "dim", "weights_hash"})
        raw_keypoints = root.get("keypoints")
        if not isinstance(raw_keypoints, list):
            raise FormatError(f"keypoints: expected a list, got {_kind(raw_keypoints)}")
        if len(raw_keypoints) > MAX_KEYPOINTS:
            raise FormatError(f"keypoints: expected {MIN_KEYPOINTS} to {MAX_KEYPOINTS} keypoints, got {len(raw_keypoints)}")
        keypoints = tuple(_parse_keypoint(raw, f"keypoints[{i}]", dim) for i, raw in enumerate(raw_keypoints))
        prov_obj = root.object("provenance")
        provenance = Provenance(
            session=prov_obj.text("session", nullable=True),
            episode=prov_obj.integer("episode", minimum=0, nullable=True),
            frame=prov_obj.integer("frame", minimum=0, nullable=True),
            created=prov_obj.timestamp("created"),
        )
        prov_obj.no_extra({"session", "episode", "frame", "created"})
        name, category = root.text("name"), root.text("category")
        surface = _parse_surface(root) if "surface" in d else None
        root.no_extra({"schema_version", "name", "category", "backend", "keypoints", "provenance", "surface"})
        problem = _invariant_problem(name, category, backend, keypoints)
        if problem is not None:
            raise FormatError(problem)
        return KnowledgeTemplate(
            name=name, category=category, backend=backend, keypoints=keypoints, provenance=provenance, surface=surface
        )

    def save(self, path: str | Path) -> None:
        """Write the template to ``path`` as JSON, atomically (parent folders are created)."""
        atomic_write_json(path, self.to_dict())

    @staticmethod
    def load(path: str | Path) -> KnowledgeTemplate:
        """Read and validate a template file.

        Raises:
            NotFoundError: ``path`` does not exist.
            FormatError: the file is not JSON or not a valid template; the message names
                the file and the line/column or field.
        """
        path = Path(path)
        d = read_json(path, "template file")
        try:
            return KnowledgeTemplate.from_dict(d)
        except FormatError as e:
            raise FormatError(f"{path}: {e}") from None


def mean_feature(features: np.ndarray, weights: Sequence[float] | None = None) -> np.ndarray:
    """(D,) float32 unit direction of the (weighted) mean of the unit rows of ``features`` (V, D):
    one keypoint's feature from V observations. A row that is itself a mean of n observations
    (a template keypoint's ``views``) is given weight n; all-zero rows have no direction and are skipped.

    Raises:
        InputError: the shapes disagree, a weight is not positive, or no direction is left.
    """
    f = np.asarray(features, dtype=np.float64)
    w = np.ones(len(f)) if weights is None else np.asarray(weights, dtype=np.float64)
    if f.ndim != 2 or f.shape[0] == 0 or w.shape != (f.shape[0],) or not (w > 0).all():
        raise InputError(f"expected (V, D) features with V >= 1 and V positive weights, got shapes {f.shape}, {w.shape}")
    norms = np.linalg.norm(f, axis=1)
    ok = norms > 0
    mean = (w[ok, None] * f[ok] / norms[ok, None]).sum(axis=0)
    length = float(np.linalg.norm(mean))
    if not length > 1e-9 * w.sum():
        raise InputError("the observations' features cancel out; they are not of one point")
    return (mean / length).astype(np.float32)


def template_from_cloud(
    cloud: SemanticCloud,
    indices: Sequence[int],
    *,
    name: str,
    category: str,
    backend: FeatureBackend,
    provenance: Provenance,
    names: Sequence[str] | None = None,
    parts: Sequence[str | None] | None = None,
) -> KnowledgeTemplate:
    """A template whose keypoints are the cloud points at ``indices``.

    Args:
        cloud: a cloud with features of dimension ``backend.dim``.
        indices: K distinct point indices, in keypoint order.
        name, category, backend, provenance: the template's fields.
        names: K keypoint names; default ``kp00, kp01, ...``.
        parts: K part names or None (see :attr:`Keypoint.part`); default none.

    Raises:
        InputError: the cloud has no features, an index is out of range or repeated,
            ``names`` has the wrong length, or K is outside [3, 64].
        BackendMismatchError: the cloud's feature dimension is not ``backend.dim``.
    """
    if cloud.features is None:
        raise InputError("the cloud has no features; lift it with a feature backend before making a template")
    if cloud.features.shape[1] != backend.dim:
        raise BackendMismatchError(
            f"cloud features have dimension {cloud.features.shape[1]} but backend {backend.name} has {backend.dim}; "
            "lift the cloud with the template's backend"
        )
    idx = np.asarray(indices)
    if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
        raise InputError(f"indices must be a 1-D sequence of integers, got shape {idx.shape} dtype {idx.dtype}")
    if idx.size and (idx.min() < 0 or idx.max() >= len(cloud)):
        raise InputError(f"indices must lie in [0, {len(cloud)}), got {idx.min()}..{idx.max()}")
    if np.unique(idx).size != idx.size:
        raise InputError("indices contain repeats; pick each point once")
    if names is None:
        names = [f"kp{i:02d}" for i in range(idx.size)]
    elif len(names) != idx.size:
        raise InputError(f"got {len(names)} names for {idx.size} indices")
    if parts is None:
        parts = [None] * idx.size
    elif len(parts) != idx.size:
        raise InputError(f"got {len(parts)} parts for {idx.size} indices")
    keypoints = []
    for kp_name, part, i in zip(names, parts, idx.tolist()):
        u, v = (int(c) for c in cloud.pixels[i])
        camera = int(cloud.camera_index[i])
        has_pixel = u >= 0 and v >= 0 and camera >= 0
        keypoints.append(
            Keypoint(
                name=kp_name,
                position=cloud.points[i],
                feature=cloud.features[i],
                pixel=(u, v) if has_pixel else None,
                camera=camera if has_pixel else None,
                part=part,
            )
        )
    return KnowledgeTemplate(
        name=name, category=category, backend=backend, keypoints=tuple(keypoints), provenance=provenance
    )


def describe(template: KnowledgeTemplate) -> str:
    """A human multi-line summary (``kdil-studio template show``); positions in mm."""
    p = template.provenance
    lines = [
        f"template {template.name}  category {template.category}  schema v{template.schema_version}",
        f"backend  {template.backend.name}  dim {template.backend.dim}  weights {template.backend.weights_hash or '-'}",
        f"source   session {_or_dash(p.session)}  episode {_or_dash(p.episode)}  frame {_or_dash(p.frame)}"
        f"  created {p.created}",
        f"{len(template.keypoints)} keypoints (position in mm, robot base frame):",
    ]
    width = max(len(n) for n in template.names)
    for kp in template.keypoints:
        x, y, z = (1000.0 * kp.position).tolist()
        source = "-" if kp.pixel is None else f"camera {kp.camera} pixel ({kp.pixel[0]}, {kp.pixel[1]})"
        norm = float(np.linalg.norm(kp.feature))
        part = "" if kp.part is None else f"  part {kp.part}"
        views = "" if kp.views == 1 else f"  {kp.views} views"
        lines.append(f"  {kp.name:<{width}}  ({x:8.1f}, {y:8.1f}, {z:8.1f})  |f| {norm:6.3f}  {source}{part}{views}")
    if template.surface is not None:
        lines.append(f"surface  {len(template.surface)} points")
    return "\n".join(lines)


def _or_dash(value: object) -> str:
    return "-" if value is None else str(value)


def json_floats(a: np.ndarray) -> list[float]:
    """float32 values as Python floats with 9 significant digits (an exact float32 round trip)."""
    return [float(f"{v:.9g}") for v in np.asarray(a).tolist()]


def same_points(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Whether two optional point arrays (a template's surface) are both None or equal as float32."""
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32))


def _invariant_problem(
    name: str, category: str, backend: FeatureBackend, keypoints: tuple[Keypoint, ...]
) -> str | None:
    """The first broken template invariant as ``"<path>: <message>"``, or None."""
    if not isinstance(name, str) or NAME_RE.fullmatch(name) is None:
        return f"name: {str(name)[:40]!r} must be 1-64 letters, digits, '_', '.' or '-', starting with a letter or digit"
    if not isinstance(category, str) or not category:
        return "category: must be a non-empty string"
    if not MIN_KEYPOINTS <= len(keypoints) <= MAX_KEYPOINTS:
        return (
            f"keypoints: expected {MIN_KEYPOINTS} to {MAX_KEYPOINTS} keypoints, got {len(keypoints)} "
            f"(matching needs at least {MIN_KEYPOINTS})"
        )
    seen: dict[str, int] = {}
    for i, kp in enumerate(keypoints):
        if kp.name in seen:
            return f"keypoints[{i}].name: {kp.name!r} is already used by keypoints[{seen[kp.name]}]"
        seen[kp.name] = i
        if kp.feature.shape[0] != backend.dim:
            return f"keypoints[{i}].feature: expected {backend.dim} numbers, got {kp.feature.shape[0]}"
    return None


def _parse_keypoint(raw: object, path: str, dim: int) -> Keypoint:
    obj = _Object(raw, path)
    name = obj.text("name")
    position = obj.numbers("position", 3)
    feature = obj.numbers("feature", dim)
    if not feature.any():
        raise FormatError(f"{path}.feature: all zeros (a keypoint needs a feature to be matched by)")
    pixel_raw = obj.get("pixel")
    if pixel_raw is not None and not (
        isinstance(pixel_raw, list)
        and len(pixel_raw) == 2
        and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= MAX_INT for c in pixel_raw)
    ):
        raise FormatError(f"{path}.pixel: expected [u, v] with non-negative integers or null, got {pixel_raw!r}")
    camera = obj.integer("camera", minimum=0, nullable=True)
    if (pixel_raw is None) != (camera is None):
        raise FormatError(f"{path}: pixel and camera must both be set or both be null")
    part = obj.text("part", nullable=True) if "part" in raw else None
    if part is not None:
        try:
            check_name(part, f"{path}.part:")
        except InputError as exc:
            raise FormatError(str(exc)) from None
    views = obj.integer("views", minimum=1) if "views" in raw else 1
    if views > MAX_VIEWS:
        raise FormatError(f"{path}.views: must be <= {MAX_VIEWS}, got {views}")
    obj.no_extra({"name", "position", "feature", "pixel", "camera", "part", "views"})
    pixel = None if pixel_raw is None else (pixel_raw[0], pixel_raw[1])
    return Keypoint(name=name, position=position, feature=feature, pixel=pixel, camera=camera, part=part, views=views)


def _parse_surface(root: _Object) -> np.ndarray:
    raw = root.get("surface")
    if not isinstance(raw, list) or not 3 <= len(raw) <= MAX_SURFACE:
        got = f"{len(raw)} points" if isinstance(raw, list) else _kind(raw)
        raise FormatError(f"surface: expected a list of 3 to {MAX_SURFACE} points [x, y, z], got {got}")
    return np.stack([_numbers(p, 3, f"surface[{i}]") for i, p in enumerate(raw)])


def _numbers(value: object, count: int, path: str) -> np.ndarray:
    """(count,) float32 of a JSON list of ``count`` finite numbers; FormatError names ``path``."""
    if not isinstance(value, list):
        raise FormatError(f"{path}: expected a list of {count} numbers, got {_kind(value)}")
    if len(value) != count:
        raise FormatError(f"{path}: expected {count} numbers, got {len(value)}")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or abs(v) > FLOAT32_MAX or not math.isfinite(v):
            raise FormatError(f"{path}[{i}]: expected a finite number, got {v!r}")
    array = np.array(value, dtype=np.float32)
    if not np.isfinite(array).all():
        raise FormatError(f"{path}: a value overflows float32")
    return array


def _utc_problem(text: object) -> str | None:
    """Why ``text`` is not an ISO 8601 UTC time, or None if it is one."""
    if not isinstance(text, str):
        return f"expected an ISO 8601 time string, got {text!r}"
    try:
        offset = datetime.fromisoformat(text).utcoffset()
    except ValueError:
        return f"{text!r} is not an ISO 8601 time"
    if offset is None or offset.total_seconds() != 0:
        return f"{text!r} must be in UTC (end with +00:00 or Z)"
    return None


def _kind(value: object) -> str:
    """The JSON type name of ``value``, for messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    return "an object"


class _Object:
    """A JSON object being validated; every accessor raises FormatError naming the field's path."""

    def __init__(self, value: object, path: str) -> None:
        if not isinstance(value, dict):
            raise FormatError(f"{path}: expected an object, got {_kind(value)}")
        self._d = value
        self._path = path

    def path(self, key: str) -> str:
        return key if self._path == "template" else f"{self._path}.{key}"

    def get(self, key: str) -> Any:
        if key not in self._d:
            raise FormatError(f"{self.path(key)}: missing")
        return self._d[key]

    def object(self, key: str) -> _Object:
        return _Object(self.get(key), self.path(key))

    def text(self, key: str, *, nullable: bool = False, allow_empty: bool = False, max_len: int = MAX_TEXT) -> Any:
        value = self.get(key)
        if value is None and nullable:
            return None
        if not isinstance(value, str):
            raise FormatError(f"{self.path(key)}: expected a string, got {_kind(value)}")
        if not value and not allow_empty:
            raise FormatError(f"{self.path(key)}: must not be empty")
        if len(value) > max_len or not value.isprintable():
            raise FormatError(f"{self.path(key)}: expected at most {max_len} printable characters, got "
                              f"{len(value)}{'' if value.isprintable() else ' with control characters'}")
        return value

    def integer(self, key: str, *, minimum: int | None = None, nullable: bool = False) -> Any:
        value = self.get(key)
        if value is None and nullable:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise FormatError(f"{self.path(key)}: expected an integer, got {_kind(value)}")
        if abs(value) > MAX_INT:
            raise FormatError(f"{self.path(key)}: expected an integer of at most {MAX_INT:.0e} in size")
        if minimum is not None and value < minimum:
            raise FormatError(f"{self.path(key)}: must be >= {minimum}, got {value}")
        return value

    def timestamp(self, key: str) -> str:
        value = self.text(key)
        problem = _utc_problem(value)
        if problem is not None:
            raise FormatError(f"{self.path(key)}: {problem}")
        return value

    def numbers(self, key: str, count: int) -> np.ndarray:
        return _numbers(self.get(key), count, self.path(key))

    def no_extra(self, allowed: set[str]) -> None:
        extra = sorted(set(self._d) - allowed)
        if extra:
            raise FormatError(f"{self.path(extra[0])}: unknown field (expected one of {', '.join(sorted(allowed))})")
