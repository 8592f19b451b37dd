"""Synthetic semantic clouds with known answers, for matching tests, benchmarks and the demo.

A procedural mug (:func:`make_object`) carries features that behave like a pretrained
extractor's in the ways that matter for template matching: distinct places mostly
have distinct features, but some do not — the rim is rotationally symmetric, the base
radially symmetric and the handle looks the same at its upper and lower halves and on
both sides — so nearest-feature (top-1) matching is ambiguous there.
:func:`make_scene` places the mug in a table scene under a random similarity
transform, occludes part of it and adds distractors whose features copy the mug's;
:func:`make_template` builds a :class:`KnowledgeTemplate` from points of the
canonical mug, so ``scene.true_positions(template.positions)`` is the exact answer.

Features live in a ``LATENT_DIM``-dimensional latent space embedded isometrically in
D dimensions: latent = ``PART_WEIGHT`` * (part direction) + ``SMOOTH_WEIGHT`` *
(random Fourier features of a per-part, symmetry-folded position, length scale
``LENGTH_SCALE``) + noise. Everything is float32 and drawn from the caller's
``np.random.Generator``, so a seed reproduces a scene exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from kdil_studio.errors import InputError
from kdil_studio.geometry.cloud import SemanticCloud, unit_rows
from kdil_studio.geometry.transforms import Sim3, random_rotation, rotation_about_z
from kdil_studio.template.model import FeatureBackend, KnowledgeTemplate, Keypoint, Provenance
from kdil_studio.template.sampling import farthest_point_sampling

MUG_RADIUS = 0.04
"""Outer radius of the mug body, metres."""
MUG_HEIGHT = 0.095
"""Height of the mug body (base at z = 0, rim at z = MUG_HEIGHT), metres."""
RIM_WIDTH = 0.005
"""Width of the flat rim ring (the wall thickness), metres."""
HANDLE_RADIUS = 0.028
"""Major radius of the half-torus handle, centred on the body wall at mid-height, metres."""
HANDLE_TUBE = 0.006
"""Tube (minor) radius of the handle, metres."""
PARTS = ("body", "rim", "base", "handle")
"""Part names; ``part_ids`` index into this tuple."""
PART_COLORS = np.array([[200, 60, 50], [235, 235, 230], [120, 40, 35], [190, 70, 60]], dtype=np.uint8)
"""(4, 3) uint8 RGB colour of each part."""
LATENT_DIM = 48
"""Dimension of the latent feature space (features have rank <= LATENT_DIM + noise rank)."""
PART_WEIGHT = 0.6
"""Weight of the per-part direction: points on different parts are ~1.4 apart in feature."""
SMOOTH_WEIGHT = 0.8
"""Weight of the smooth position component: points 1 cm apart on one part are ~0.4 apart."""
LENGTH_SCALE = 0.02
"""Length scale of the smooth component's kernel, metres."""
OBJECT_FEATURE_NOISE = 0.08
"""Expected norm of the per-point feature noise of the canonical object (unit features)."""
NOISE_RANK = 24
"""Rank of a scene's added feature noise (low rank keeps 200k x 384 generation under 1 s)."""
FEATURE_BACKEND = "synthetic"
"""Backend name of synthetic features; templates use ``FeatureBackend("synthetic", D, "none")``."""


class SyntheticObject(NamedTuple):
    """Surface samples of the canonical mug in its own frame (z up, handle towards +x)."""

    points: np.ndarray
    """(n, 3) float32 positions, metres; base centre at the origin."""
    features: np.ndarray
    """(n, D) float32 features of roughly unit norm."""
    part_ids: np.ndarray
    """(n,) int8 index into :data:`PARTS`."""


@dataclass(frozen=True)
class SyntheticScene:
    """A table scene holding one transformed, partly occluded mug and distractors."""

    cloud: SemanticCloud
    """All N points in the order: visible mug, clutter copies, table; pixels and cameras are -1."""
    transform: Sim3
    """True map from the stretched instance's frame to the scene (robot base) frame."""
    object_index: np.ndarray
    """(N,) int64 index of each cloud point into the mug's points, -1 for distractors."""
    visible: np.ndarray
    """(n,) bool over the mug's points: survived the occlusion (is in the cloud)."""
    stretch: np.ndarray
    """(3,) float32 per-axis stretch of this mug instance in its own frame (x = y radial, z height)."""

    def true_positions(self, positions: np.ndarray) -> np.ndarray:
        """(K, 3) float32 scene positions of (K, 3) canonical-mug positions (``template.positions``).

        The canonical positions are stretched by :attr:`stretch`, then mapped by :attr:`transform`.
        """
        return self.transform.apply(np.asarray(positions, dtype=np.float32) * self.stretch)


def make_object(rng: np.random.Generator, n_points: int = 20_000, dim: int = 384) -> SyntheticObject:
    """Sample a procedural mug: body wall, rim ring, base disc and a half-torus handle.

    Points are spread uniformly by area (about 0.6 points/mm² for the default 20k).
    Features: see the module docstring; the smooth component sees the body's full
    position (a printed pattern, so the body is unambiguous), the rim's (radius, height)
    only, the base's radius only and the handle's (x, |y|, |z - mid-height|).

    Args:
        rng: source of all randomness.
        n_points: number of surface samples n (>= 100).
        dim: feature dimension D (>= 8); below ``LATENT_DIM`` the latent space has D
            dimensions, so features are less distinctive (a low-dimensional backend).

    Returns:
        The :class:`SyntheticObject` (points, features, part_ids).
    """
    if n_points < 100:
        raise InputError(f"a synthetic object needs at least 100 points, got {n_points}")
    if dim < 8:
        raise InputError(f"feature dim must be at least 8, got {dim}")
    rank = _latent_rank(dim)
    inner = MUG_RADIUS - RIM_WIDTH
    areas = np.array(
        [
            2 * np.pi * MUG_RADIUS * MUG_HEIGHT,
            np.pi * (MUG_RADIUS**2 - inner**2),
            np.pi * MUG_RADIUS**2,
            2 * np.pi * HANDLE_TUBE * np.pi * HANDLE_RADIUS,
        ]
    )
    counts = rng.multinomial(n_points, areas / areas.sum())
    u = rng.random((n_points, 2))
    part_ids = np.repeat(np.arange(len(PARTS), dtype=np.int8), counts)
    points = np.empty((n_points, 3))
    folded = np.empty((n_points, 3))
    s = np.cumsum(np.concatenate([[0], counts]))
    body, rim, base, handle = (slice(s[i], s[i + 1]) for i in range(len(PARTS)))

    theta = 2 * np.pi * u[body, 0]
    points[body] = np.stack([MUG_RADIUS * np.cos(theta), MUG_RADIUS * np.sin(theta), MUG_HEIGHT * u[body, 1]], 1)
    folded[body] = points[body]

    theta = 2 * np.pi * u[rim, 0]
    rho = np.sqrt(inner**2 + (MUG_RADIUS**2 - inner**2) * u[rim, 1])
    points[rim] = np.stack([rho * np.cos(theta), rho * np.sin(theta), np.full_like(rho, MUG_HEIGHT)], 1)
    folded[rim] = np.stack([rho, np.full_like(rho, MUG_HEIGHT), np.zeros_like(rho)], 1)

    theta = 2 * np.pi * u[base, 0]
    rho = MUG_RADIUS * np.sqrt(u[base, 1])
    points[base] = np.stack([rho * np.cos(theta), rho * np.sin(theta), np.zeros_like(rho)], 1)
    folded[base] = np.stack([rho, np.zeros_like(rho), np.zeros_like(rho)], 1)

    sweep = np.pi * (u[handle, 0] - 0.5)
    tube = 2 * np.pi * u[handle, 1]
    ring = HANDLE_RADIUS + HANDLE_TUBE * np.cos(tube)
    points[handle] = np.stack(
        [MUG_RADIUS + ring * np.cos(sweep), HANDLE_TUBE * np.sin(tube), MUG_HEIGHT / 2 + ring * np.sin(sweep)], 1
    )
    folded[handle] = np.abs(points[handle] - [0.0, 0.0, MUG_HEIGHT / 2])

    part_dirs = unit_rows(rng.standard_normal((len(PARTS), rank)))
    freqs = rng.standard_normal((3, rank)) / LENGTH_SCALE
    phases = rng.uniform(0, 2 * np.pi, rank)
    smooth = unit_rows(np.cos(folded @ freqs + phases))
    latent = PART_WEIGHT * part_dirs[part_ids] + SMOOTH_WEIGHT * smooth
    latent += OBJECT_FEATURE_NOISE / np.sqrt(rank) * rng.standard_normal(latent.shape)
    features = latent.astype(np.float32) @ _embedding(rng, rank, dim)
    return SyntheticObject(points.astype(np.float32), features, part_ids)


def make_scene(
    rng: np.random.Generator,
    template_object: SyntheticObject,
    n_points: int = 50_000,
    occlusion: float = 0.3,
    n_distractors: int = 2,
    noise_mm: float = 1.0,
    feature_noise: float = 0.08,
    max_tilt_deg: float = 20.0,
    stretch: float = 0.08,
) -> SyntheticScene:
    """Place a mug instance on a table under a random Sim3, with look-alike clutter around.

    The instance is the canonical mug stretched in its own frame by a radial and a height
    factor, each uniform in [1 - ``stretch``, 1 + ``stretch``] — a shape difference no
    similarity transform absorbs (as between instances of a category). The transform has
    scale in [0.8, 1.25], any rotation about z after a tilt of up to ``max_tilt_deg``
    about a random horizontal axis, and puts the mug's lowest point on the table
    (z = 0) at x in [0.35, 0.65] m, y in [-0.2, 0.2] m. The points on the far
    side from a random horizontal view direction (the ``occlusion`` fraction with the
    smallest projection on it) are removed. Distractors:

    - ``n_distractors`` clutter blobs: copies of the mug's points (and features) within
      3.5 cm of a random mug point, under their own random rotation, placed on the table
      at least 15 cm from the mug — repeated features at wrong places;
    - a table plane filling the cloud to ``n_points``, with a "table" feature, and a
      5 cm stain on it whose features copy one random mug point's feature.

    Every point gets N(0, ``noise_mm``) position noise per axis and fresh feature noise
    of expected norm ``feature_noise`` (rank ``NOISE_RANK``, so 200k points take < 1 s);
    the features are then scaled to unit length, as a voxelised lift makes them
    (:attr:`SemanticCloud.unit_features`).

    Args:
        rng: source of all randomness.
        template_object: the canonical mug, from :func:`make_object`.
        n_points: total number of cloud points N.
        occlusion: fraction of the mug's points removed, in [0, 0.9].
        n_distractors: number of clutter blobs.
        noise_mm: position noise standard deviation, millimetres.
        feature_noise: expected norm of the added feature noise.
        max_tilt_deg: largest tilt of the mug's axis from vertical, degrees.
        stretch: largest relative radial and height stretch of the instance, in [0, 0.5).

    Returns:
        The :class:`SyntheticScene`.

    Raises:
        InputError: ``occlusion`` is outside [0, 0.9], ``stretch`` outside [0, 0.5), or
            ``n_points`` is too small to hold the visible mug, the blobs and 1000 table points.
    """
    if not 0.0 <= occlusion <= 0.9:
        raise InputError(f"occlusion must lie in [0, 0.9], got {occlusion}")
    if not 0.0 <= stretch < 0.5:
        raise InputError(f"stretch must lie in [0, 0.5), got {stretch}")
    canonical, obj_features, obj_parts = template_object
    n_obj, dim = obj_features.shape
    radial, height = rng.uniform(1.0 - stretch, 1.0 + stretch, 2)
    instance_stretch = np.array([radial, radial, height], dtype=np.float32)
    obj_points = canonical * instance_stretch

    scale = float(rng.uniform(0.8, 1.25))
    axis = np.array([*unit_rows(rng.standard_normal((1, 2)))[0], 0.0])
    tilt = _axis_angle(axis, np.deg2rad(rng.uniform(0.0, max_tilt_deg)))
    rotation = (rotation_about_z(rng.uniform(0, 2 * np.pi)) @ tilt).astype(np.float32)
    placed = Sim3(scale, rotation, np.zeros(3, dtype=np.float32)).apply(obj_points)
    shift = np.array([rng.uniform(0.35, 0.65), rng.uniform(-0.2, 0.2), -placed[:, 2].min()], dtype=np.float32)
    transform = Sim3(scale, rotation, shift)
    placed += shift

    view = np.array([*unit_rows(rng.standard_normal((1, 2)))[0], 0.0])
    depth = placed @ view
    visible = depth >= np.quantile(depth, occlusion) if occlusion > 0 else np.ones(n_obj, dtype=bool)
    centre = placed[:, :2].mean(0)

    positions = [placed[visible]]
    sources = [np.flatnonzero(visible)]
    for _ in range(n_distractors):
        seed_point = obj_points[rng.integers(n_obj)]
        chunk = np.flatnonzero(np.linalg.norm(obj_points - seed_point, axis=1) < 0.035)
        angle = rng.uniform(0, 2 * np.pi)
        where = centre + rng.uniform(0.15, 0.3) * np.array([np.cos(angle), np.sin(angle)])
        copy = Sim3(scale, random_rotation(rng), np.zeros(3, dtype=np.float32)).apply(obj_points[chunk])
        copy += np.array([*where, 0.0], dtype=np.float32) - [*copy[:, :2].mean(0), copy[:, 2].min()]
        positions.append(copy)
        sources.append(chunk)
    n_table = n_points - sum(len(p) for p in positions)
    if n_table < 1000:
        raise InputError(f"n_points={n_points} is too small: the mug and clutter alone take {n_points - n_table}")

    table = np.zeros((n_table, 3), dtype=np.float32)
    table[:, :2] = centre + rng.uniform(-0.4, 0.4, (n_table, 2))
    stain_centre = centre + 0.2 * unit_rows(rng.standard_normal((1, 2)))[0]
    stain = np.linalg.norm(table[:, :2] - stain_centre, axis=1) < 0.05
    source = np.concatenate(sources)
    n_src = len(source)
    coeff = rng.standard_normal((n_points, NOISE_RANK + 1), dtype=np.float32)
    coeff *= np.float32(feature_noise / np.sqrt(NOISE_RANK))
    coeff[:, NOISE_RANK] = 0.0
    coeff[n_src:, NOISE_RANK] = np.where(stain, 0.0, 1.0)
    table_feature = unit_rows(rng.standard_normal((1, dim))).astype(np.float32)
    features = coeff @ np.concatenate([_embedding(rng, NOISE_RANK, dim), table_feature])
    features[:n_src] += obj_features[source]
    features[n_src + np.flatnonzero(stain)] += obj_features[rng.integers(n_obj)]

    points = np.concatenate([*positions, table])
    points += rng.normal(0.0, noise_mm / 1000.0, points.shape).astype(np.float32)
    object_index = np.full(n_points, -1, dtype=np.int64)
    object_index[: len(sources[0])] = sources[0]
    cloud = SemanticCloud(
        points=points,
        colors=np.concatenate([PART_COLORS[obj_parts[source]], np.full((n_table, 3), 150, dtype=np.uint8)]),
        features=unit_rows(features, in_place=True),
        pixels=np.full((n_points, 2), -1, dtype=np.int32),
        camera_index=np.full(n_points, -1, dtype=np.int16),
        unit_features=True,
    )
    return SyntheticScene(
        cloud=cloud, transform=transform, object_index=object_index, visible=visible, stretch=instance_stretch
    )


def keypoint_indices(template_object: SyntheticObject, n_keypoints: int, rng: np.random.Generator) -> np.ndarray:
    """(K,) int64 indices of K mug points by farthest point sampling over position, from a random start."""
    return farthest_point_sampling(template_object.points, n_keypoints, rng=rng)


def make_template(
    template_object: SyntheticObject, indices: np.ndarray, name: str = "synthetic-mug"
) -> KnowledgeTemplate:
    """A mug template whose keypoints are the canonical mug's points at ``indices``.

    Positions are in the mug's own frame, so a scene's answer is
    ``scene.true_positions(template.positions)``. Keypoints are named
    ``<part><index>`` (e.g. ``rim3``); the backend is ``FeatureBackend("synthetic", D, "none")``.
    """
    points, features, part_ids = template_object
    keypoints = tuple(
        Keypoint(name=f"{PARTS[part_ids[i]]}{k}", position=points[i], feature=features[i])
        for k, i in enumerate(np.asarray(indices).tolist())
    )
    return KnowledgeTemplate(
        name=name,
        category="mug",
        backend=FeatureBackend(FEATURE_BACKEND, int(features.shape[1]), "none"),
        keypoints=keypoints,
        provenance=Provenance(session=None, episode=None, frame=None, created="2025-01-01T00:00:00+00:00"),
    )


def _latent_rank(dim: int) -> int:
    """Dimension of the latent space behind D-dimensional features: min(LATENT_DIM, D)."""
    return min(LATENT_DIM, dim)


def _embedding(rng: np.random.Generator, rank: int, dim: int) -> np.ndarray:
    """(rank, dim) float32 matrix with orthonormal rows: an isometric embedding of R^rank.

    Symmetric orthonormalisation ``G (GᵀG)^(-1/2)`` of a gaussian matrix (faster than QR).
    """
    g = rng.standard_normal((dim, rank))
    eigenvalues, eigenvectors = np.linalg.eigh(g.T @ g)
    q = g @ (eigenvectors / np.sqrt(eigenvalues)) @ eigenvectors.T
    return np.ascontiguousarray(q.T, dtype=np.float32)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) float32 rotation by ``angle`` radians about the unit ``axis`` (Rodrigues)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return (np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k).astype(np.float32)
