"""Parameters of template matching (paper, "Knowledge Template Matching").

Defaults start from the paper's code and were checked on the synthetic mug scenes of
:mod:`kdil_studio.data.synthetic` (20 seeds, N = 50k, K = 12); the reason for each
is written next to it. Distances in feature space are between L2-normalised features,
so they lie in [0, 2].
"""

from __future__ import annotations

from dataclasses import dataclass

from kdil_studio.errors import InputError


@dataclass(frozen=True)
class MatchParams:
    """Thresholds and budgets of coarse (RANSAC + Umeyama) and fine matching."""

    feature_threshold: float = 1.2
    """δ_f: a cloud point is a candidate for a keypoint within this feature distance.
    The paper's value; it only excludes clearly different parts (≈1.4 apart), the
    candidate ranking and RANSAC do the rest."""
    nms_radius: float = 0.005
    """Metres; a candidate closer than this to a better one is suppressed. 5 mm keeps one
    candidate per blob of near-identical points without merging distinct places."""
    max_candidates: int = 30
    """M: candidates kept per keypoint after NMS (the paper's code). On the synthetic
    scenes keypoints keep 12-30; RANSAC cost grows only linearly with M."""
    candidate_pool: int = 256
    """Best-feature points per keypoint that NMS looks at (torch.topk), so NMS costs
    O(K·pool²) instead of O(K·N²): 256 give 12-30 NMS survivors per keypoint on the
    synthetic scenes, and the (K, 256, 256) suppression matrix is ~1 ms."""
    inlier_threshold: float = 0.01
    """ε, metres: a keypoint is an inlier when one of its candidates lies this close to its
    transformed template position. 1 cm is the paper's Mug tolerance; tighter drops true
    inliers under 1 mm noise plus a template-to-instance shape difference."""
    fine_radius: float = 0.03
    """δ_p, metres: fine matching searches this far around a coarse prediction. 3 cm
    absorbs the coarse error and the keypoint shift between instances of a category."""
    beta: float = 10.0
    """β, per metre: weight of the distance to the coarse prediction in fine matching;
    10/m makes 1 cm cost as much as 0.1 feature distance, so the feature decides within
    a few mm and position breaks ties on symmetric parts. Measured fine error (visible
    keypoints, 20 scenes): median 1.4 mm for β = 3 and 10; β = 30 lets position
    outweigh features (max 12 mm)."""
    scale_bounds: tuple[float, float] = (1.0 / 1.5, 1.5)
    """Allowed scale of a hypothesis relative to the template; category instances
    differ by less than 1.5x, and the bound rejects collapsed fits."""
    n_hypotheses: int = 2048
    """Triplet hypotheses sampled per call (one torch batch). Synthetic scenes need far
    fewer, rendered ones do not: on 12 scenes per category with kdil-dense (3 refits), 1024 raised
    the FPS-template coarse+fine error from 4.2 to 5.7 cm (tool) and 2.5 to 3.9 cm
    (drawer). ~85 % are rejected by the side-length test before the SVD."""
    similarity_power: float = 4.0
    """p: a coarse inlier pair counts its gap's biweight times s^p, s = 1 - d/2 its feature
    similarity (see :func:`kdil_studio.matching.coarse._weights`); p = 0 counts geometry
    only. Of the gross coarse misses on the scans with p = 0 (> 5 cm; 23 of 120 poses), 20
    were transforms with a higher soft inlier count than the true pose refit from the
    truth: more pairs, not better-matched ones; the other 3 (cabinet) were never sampled. Mean coarse+fine error over 30 poses of the fork / spoon /
    spatula / cabinet with p = 0, 1, 2, 4, 8: 2.28 / 4.22 / 4.17 / 6.63, 1.87 / 3.90 /
    3.73 / 4.99, 1.83 / 3.90 / 3.79 / 5.13, 1.44 / 3.33 / 3.81 / 4.95 and 1.77 / 3.60 /
    5.30 / 8.01 cm. On the 100 simulated scenes per category (not used to choose p), p = 4
    against 0, coarse+fine, table in: mug named 0.94 vs 0.99 cm, fps 1.14 vs 1.13; tool
    named 1.10 vs 1.14, fps 1.83 vs 2.03; drawer named 1.72 vs 1.81, fps 1.99 vs 1.93."""
    refine_top: int = 8
    """The best hypotheses refit together in one batch (local optimisation); the best
    refit wins. On 20 synthetic scenes the worst coarse error was 21 mm refitting 1 or 2,
    6.5 mm with 4 and 5.9 mm with 8; batched, 8 cost little more than 1."""
    max_refits: int = 3
    """Most refit rounds after RANSAC (each ~100 small tensor ops). On 36 synthetic scenes
    (N = 50k, K = 12, 72 matches) 3, 5 and 10 rounds give the same errors (coarse mean
    2.33 vs 2.36 mm); on 12 rendered scenes per category with kdil-dense, 3 rounds match
    5 to 0.1 cm in every row (tool fps coarse+fine 4.16 vs 4.21 cm)."""
    verify: bool = True
    """Pick the coarse transform by dense verification (:func:`kdil_studio.matching.coarse.verify`)
    instead of by the soft inlier count (docs/appearance.md). Scan FPS rows, coarse+fine, 10
    poses, off / on: YCB mug 2.97 / 2.95 cm, GSO mug 1.61 / 1.44, spatula 3.18 / 1.06 (MuJoCo);
    2.45 / 2.27, 1.69 / 1.42, 0.97 / 0.84 (ray-cast, flat). Simulated, 6 scenes: mug named
    1.11 / 0.99, tool named 1.03 / 0.84, fps 1.32 / 1.24 and 1.33 / 1.34."""
    verify_top: int = 64
    """With ``verify``: the most supported hypotheses scored densely before the refits (the
    ``refine_top`` best verified are refit). On a symmetric wall a keypoint's 30 candidates
    cover part of it, so the true pose can rank below 8 spun ones by support."""
    verify_radius: float = 0.01
    """Metres: how far from a predicted keypoint dense verification looks for agreeing points."""
    part_rounds: int = 6
    """Rounds of part refits in fine matching for a template with parts
    (:func:`kdil_studio.matching.fine.refine_parts`); 0 refines every keypoint around the
    coarse prediction alone. The shipped mug template (rim and handle) on the GSO mug, whose
    rim is 1.7x the template's with an ordinary handle, 11 poses, MuJoCo textured, mean over
    the 7 keypoints: 1.97 cm with 0 rounds, 1.79 with 1, 1.60 with 3, 1.53 with 6 and 10;
    the YCB mug 1.00 / 0.97 cm with 0 / 6."""
    surface: bool = True
    """Fine matching of a template with a surface and no parts aligns the surface
    (:mod:`kdil_studio.matching.surface`); False refines keypoint by keypoint as for any other."""
    surface_tau: float = 1.0
    """τ: a surface candidate may lose at most this much dense verification against the coarse fit
    (one keypoint's full agreement). Chosen on simulated layouts (30 per category, mug / tool /
    drawer c+f cm, τ = 0.5, 1, 2): see docs/appearance.md section 5g."""
    surface_turns: tuple[float, ...] = (-20.0, -10.0, 10.0, 20.0)
    """Degrees about the vertical that ICP also starts from: the coarse fit's turn about a mug's
    axis was 12.9° on average where it missed (docs/appearance.md, section 5f)."""
    min_triangle_ratio: float = 0.1
    """A template triplet is degenerate when 2·area / (longest side)² is below this
    (a needle-like triangle leaves the rotation about its long side undetermined)."""

    def __post_init__(self) -> None:
        positive = ("feature_threshold", "nms_radius", "inlier_threshold", "fine_radius", "min_triangle_ratio",
                    "verify_radius")
        for name in positive:
            if not getattr(self, name) > 0:
                raise InputError(f"MatchParams.{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_candidates", "candidate_pool", "n_hypotheses", "refine_top", "verify_top"):
            if getattr(self, name) < 1:
                raise InputError(f"MatchParams.{name} must be >= 1, got {getattr(self, name)}")
        if self.candidate_pool < self.max_candidates:
            raise InputError(f"MatchParams.candidate_pool ({self.candidate_pool}) must be >= max_candidates")
        if self.beta < 0 or self.max_refits < 0 or self.similarity_power < 0 or self.part_rounds < 0 \
                or self.surface_tau < 0:
            raise InputError("MatchParams.beta, max_refits, similarity_power, part_rounds and surface_tau must be >= 0")
        if not all(abs(t) <= 180 for t in self.surface_turns):
            raise InputError(f"MatchParams.surface_turns must be degrees in [-180, 180], got {self.surface_turns}")
        low, high = self.scale_bounds
        if not 0 < low <= 1 <= high:
            raise InputError(f"MatchParams.scale_bounds must satisfy 0 < low <= 1 <= high, got {self.scale_bounds}")
