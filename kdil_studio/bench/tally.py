"""The error tally of the matching benchmarks (:mod:`kdil_studio.bench.matching_accuracy`,
:mod:`kdil_studio.bench.scans`): errors per row key, their rows and breakdowns."""

from __future__ import annotations

import numpy as np

MATCHED_CM = 3.0
"""A keypoint is matched when its error is below this (paper, Table IV)."""
GROUPS = ("instance", "opening_cm")
"""Breakdowns of the simulated rows: by unseen instance, and by the drawer's opening in
1 cm bins (``"0-1"`` … ``"4-5"``): the eval scenes open it 0-5 cm while a template is
rigid, so its tray keypoints and its cabinet keypoints disagree more the wider it is open."""


class Tally:
    """Errors (m), hidden flags, times (ms) and keypoint names per row key, and the errors per
    (row key, group value) for the breakdowns of :data:`GROUPS`."""

    def __init__(self) -> None:
        self.errors: dict[tuple, list[np.ndarray]] = {}
        self.hidden: dict[tuple, list[np.ndarray]] = {}
        self.times: dict[tuple, list[float]] = {}
        self.scenes: dict[tuple, int] = {}
        self.by_group: dict[str, dict[tuple, list[np.ndarray]]] = {g: {} for g in GROUPS}
        self.names: dict[tuple, tuple[str, ...]] = {}

    def add(self, key: tuple, errors: np.ndarray, ms: float, groups: dict[str, str] | None = None,
            hidden: np.ndarray | None = None, names: tuple[str, ...] | None = None) -> None:
        """One scene's (K,) errors (m) under ``key``; ``groups`` names the scene's value of some
        of :data:`GROUPS` (e.g. ``{"instance": "mug_tall_red"}``), ``hidden`` (K,) bool marks
        keypoints whose true position the cloud does not show (default: none), ``names`` the K
        keypoint names."""
        errors = np.asarray(errors, dtype=np.float64)
        hidden = np.zeros(errors.shape, bool) if hidden is None else np.asarray(hidden, bool)
        self.errors.setdefault(key, []).append(errors)
        self.hidden.setdefault(key, []).append(hidden)
        self.times.setdefault(key, []).append(float(ms))
        self.scenes[key] = self.scenes.get(key, 0) + 1
        for group, value in (groups or {}).items():
            self.by_group[group].setdefault((*key, value), []).append(errors)
        if names is not None:
            self.names[key] = tuple(names)

    def rows(self, fields: tuple[str, ...]) -> list[dict]:
        out = []
        for key, errs in self.errors.items():
            e = np.concatenate(errs) * 100.0
            seen = ~np.concatenate(self.hidden[key])
            out.append({
                **dict(zip(fields, key)),
                "mean_error_cm": float(e.mean()),
                "median_error_cm": float(np.median(e)),
                "matched_rate": float(np.mean(e < MATCHED_CM)),
                "median_ms": float(np.median(self.times[key])),
                "n_scenes": self.scenes[key],
                "n_keypoints": int(e.size),
                "hidden_rate": float(1.0 - seen.mean()),
                "visible_mean_error_cm": float(e[seen].mean()) if seen.any() else None,
                "visible_matched_rate": float(np.mean(e[seen] < MATCHED_CM)) if seen.any() else None,
            })
        return out

    def group_rows(self, fields: tuple[str, ...], group: str) -> list[dict]:
        """Per (row key, value of ``group``): mean error (cm), matched rate and scene count."""
        out = []
        for key, errs in self.by_group[group].items():
            e = np.concatenate(errs) * 100.0
            out.append({**dict(zip((*fields, group), key)), "mean_error_cm": float(e.mean()),
                        "matched_rate": float(np.mean(e < MATCHED_CM)), "n_scenes": len(errs)})
        return out

    def keypoint_rows(self, fields: tuple[str, ...]) -> list[dict]:
        """Per (row key, keypoint name): mean error (cm), matched rate, hidden rate, scene count."""
        out = []
        for key, names in self.names.items():
            e = np.stack(self.errors[key]) * 100.0  # (scenes, K): one template per key
            hidden = np.stack(self.hidden[key])
            for k, name in enumerate(names):
                out.append({**dict(zip((*fields, "keypoint"), (*key, name))), "mean_error_cm": float(e[:, k].mean()),
                            "matched_rate": float(np.mean(e[:, k] < MATCHED_CM)),
                            "hidden_rate": float(hidden[:, k].mean()), "n_scenes": len(e)})
        return out
