"""Fine matching by the template's surface: align the object's recorded shape to the cloud.

For a template with a :attr:`~kdil_studio.template.model.KnowledgeTemplate.surface` (the
object's points in the template's frame) and no parts, fine matching does not move keypoints
one by one; it refines the coarse transform by ICP of the surface and keeps the keypoints
rigid with it. Features seen from one view are biased (a mug's coarse fit turns ~13° about its
axis on the scans, docs/appearance.md section 5f); the shape is not.

Candidates: the coarse transform itself, ICP from it, and ICP from it turned by each of
``params.surface_turns`` degrees about the vertical (+z of the robot base frame, where objects
stand) through the surface's centre. ICP is open3d's point-to-plane at 2, 1 and 0.5 cm
correspondence distance in turn, onto the cloud's points within 3 cm of the coarse surface's
box (table included, as in every frame). Each candidate gets two scores: *coverage*, the mean
``exp(-(d / 3 mm)²)`` over the surface points of their distance d to the nearest cloud point,
and the coarse stage's dense feature *verification*
(:func:`kdil_studio.matching.coarse.verify`). The candidate of best coverage among those whose
verification is within ``params.surface_tau`` of the coarse transform's wins, so geometry
decides among feature-plausible poses and a fit that slides the keypoints off their features is
refused. τ = 1 (one keypoint's full agreement) was chosen on 30 simulated layouts of a mug and a
tool: c+f mean error 0.96 → 0.66 and 0.63 → 0.56 cm (docs/appearance.md, section 5g).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import torch
from scipy.spatial import cKDTree

from kdil_studio.geometry.transforms import Sim3, rotation_about_z
from kdil_studio.matching.coarse import verify
from kdil_studio.matching.params import MatchParams
from kdil_studio.matching.top1 import feature_distance

ICP_DISTANCES_M = (0.02, 0.01, 0.005)
"""Correspondence distances of the ICP rounds, coarse to fine: 2 cm reaches a coarse fit that is
~1 cm off, 5 mm ends at about the cloud's spacing."""
ICP_ITERATIONS = 30
"""Most iterations per round (open3d stops earlier once the fit no longer changes)."""
REACH_M = 0.03
"""Metres around the transformed surface's box that the cloud is cropped to."""
COVERAGE_SIGMA_M = 0.003
"""Length scale of the coverage score: about the depth noise of a surface point."""
NORMAL_RADIUS_M = 0.01
"""Radius of the cloud's normal estimation (at most 30 neighbours)."""


@dataclass(frozen=True)
class SurfaceFit:
    """The keypoints of the chosen candidate, with the scores every candidate got."""

    positions: np.ndarray
    """(K, 3) float32 keypoint positions, metres: the template's, by the chosen transform."""
    index: np.ndarray
    """(K,) int64 the cloud point nearest each keypoint if within ``params.verify_radius``, else -1."""
    feature_distance: np.ndarray
    """(K,) float32 feature distance at that point; NaN where none."""
    transform: Sim3
    """The chosen transform template -> cloud."""
    chosen: int
    """Index of the chosen candidate: 0 the coarse transform, 1 ICP from it, 2.. ICP from the turns."""
    coverage: np.ndarray
    """(C,) float32 coverage of each candidate, in [0, 1]."""
    verification: np.ndarray
    """(C,) float32 dense verification score of each candidate."""


def refine_surface(surface: np.ndarray, coarse: Sim3, template_positions: np.ndarray, points: torch.Tensor,
                   sim: torch.Tensor, params: MatchParams) -> SurfaceFit:
    """Choose among the coarse transform and its ICP refinements (module docstring).

    Args:
        surface: (S, 3) float32 object surface in the template's frame, metres.
        coarse: the coarse transform template -> cloud.
        template_positions: (K, 3) float32 template keypoints, metres.
        points: (N, 3) float32 cloud positions, metres.
        sim: (K, N) float32 cosine similarity keypoint-to-point.
        params: surface_turns (degrees), surface_tau, verify_radius and the verification's.

    Returns:
        The :class:`SurfaceFit`; the coarse transform (candidate 0) when fewer than 3 cloud
        points lie near the surface.
    """
    m0 = coarse.matrix().astype(np.float64)
    src = surface.astype(np.float64) @ m0[:3, :3].T + m0[:3, 3]
    cloud = points.cpu().numpy()
    low, high = src.min(axis=0) - REACH_M, src.max(axis=0) + REACH_M
    near = cloud[np.all((cloud >= low) & (cloud <= high), axis=1)].astype(np.float64)
    moves = [np.eye(4)]
    if len(near) >= 3:
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near))
        target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS_M, max_nn=30))
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
        centre = src.mean(axis=0)
        turns = [np.eye(4)] + [_turn(np.radians(deg), centre) for deg in params.surface_turns]
        moves += [_icp(source, target, start) for start in turns]
    tree = cKDTree(near if len(near) else cloud.astype(np.float64))
    coverage = np.array([np.mean(np.exp(-(tree.query(src @ t[:3, :3].T + t[:3, 3])[0] / COVERAGE_SIGMA_M) ** 2))
                         for t in moves], dtype=np.float32)
    matrices = [t @ m0 for t in moves]
    kp = template_positions.astype(np.float64)
    predicted = np.stack([kp @ m[:3, :3].T + m[:3, 3] for m in matrices]).astype(np.float32)
    verification = verify(torch.from_numpy(predicted), points, sim, params).cpu().numpy()
    allowed = verification >= verification[0] - params.surface_tau
    chosen = int(np.argmax(np.where(allowed, coverage, -1.0)))
    positions = predicted[chosen]
    # K x N distances in float64: a few ms, where a k-d tree over the whole cloud took ~30 ms to build
    gap, nearest = torch.cdist(torch.from_numpy(positions).to(points.device, torch.float64), points.double()).min(dim=1)
    index = torch.where(gap <= params.verify_radius, nearest, -1).cpu().numpy().astype(np.int64)
    distance = np.full(len(index), np.nan, dtype=np.float32)
    found = np.flatnonzero(index >= 0)
    if found.size:
        distance[found] = feature_distance(sim[torch.from_numpy(found), torch.from_numpy(index[found])]).cpu().numpy()
    return SurfaceFit(positions=positions, index=index, feature_distance=distance,
                      transform=Sim3.from_matrix(matrices[chosen]), chosen=chosen, coverage=coverage,
                      verification=verification.astype(np.float32))


def _turn(angle: float, centre: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by ``angle`` radians about the vertical through ``centre`` (3,)."""
    t = np.eye(4)
    t[:3, :3] = rotation_about_z(angle)
    t[:3, 3] = centre - t[:3, :3] @ centre
    return t


def _icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, start: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform of ``source`` onto ``target`` by point-to-plane ICP from ``start``."""
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=ICP_ITERATIONS)
    t = start
    for distance in ICP_DISTANCES_M:
        t = o3d.pipelines.registration.registration_icp(source, target, distance, t, estimation, criteria).transformation
    return np.asarray(t)
