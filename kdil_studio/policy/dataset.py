"""Training windows for the policy: (first-frame keypoints, state, progress) -> action chunk.

Each episode is reduced to three arrays (:class:`PolicyEpisode`): the keypoints matched
on its first frame (K, 3) — as at execution, where keypoints come from the first frame
only ([paper] "Execution") — and its states and actions (T, 10). A sample at step t is

- obs: keypoints (K, 3), state[t] (10,), progress t / T (T = that episode's length),
- target: actions[t : t + horizon] (horizon, 10), padded past the end by repeating the
  last action (the robot holds its final target).

Any keypoint source feeds the same arrays: the oracle path reads ``keypoints_gt[0]``
of a recorded episode, the matching sources (fine / coarse / top1) pass keypoints from
a matching cache to :func:`from_arrays`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kdil_studio.errors import InputError


@dataclass(frozen=True)
class PolicyEpisode:
    """One demonstration as the policy sees it."""

    keypoints: np.ndarray
    """(K, 3) float32 keypoints of the first frame, base frame, all task templates in
    a fixed order (mug task: coaster then mug)."""
    states: np.ndarray
    """(T, 10) float32 robot states."""
    actions: np.ndarray
    """(T, 10) float32 actions (target states)."""

    @property
    def length(self) -> int:
        return int(self.states.shape[0])


def from_arrays(keypoints: np.ndarray, states: np.ndarray, actions: np.ndarray) -> PolicyEpisode:
    """Validate shapes and build a :class:`PolicyEpisode` (float32 copies)."""
    kp = np.asarray(keypoints, dtype=np.float32)
    st = np.asarray(states, dtype=np.float32)
    ac = np.asarray(actions, dtype=np.float32)
    if kp.ndim != 2 or kp.shape[1] != 3 or kp.shape[0] == 0:
        raise InputError(f"keypoints must be (K, 3) with K >= 1, got {kp.shape}")
    if st.ndim != 2 or st.shape[1] != 10 or ac.shape != st.shape or st.shape[0] == 0:
        raise InputError(f"states and actions must both be (T, 10), T >= 1, got {st.shape} and {ac.shape}")
    for name, a in (("keypoints", kp), ("states", st), ("actions", ac)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name} contain NaN or inf")
    return PolicyEpisode(kp, st, ac)


def oracle_episode(episode) -> PolicyEpisode:
    """From an in-memory :class:`kdil_studio.data.episode.Episode` or a dataset
    ``EpisodeView``: ground-truth keypoints of frame 0 (simulator order = task roles order)."""
    if hasattr(episode, "frames"):
        get = episode.frames.__getitem__
    else:
        get = episode.array
    return from_arrays(get("keypoints_gt")[0], get("state"), get("action"))


class WindowSampler:
    """All (episode, t) windows of a list of episodes; draws batches with a numpy Generator.

    Args:
        episodes: the demonstrations (same K for all).
        horizon: length of the action chunk.
    """

    def __init__(self, episodes: list[PolicyEpisode], horizon: int) -> None:
        if not episodes:
            raise InputError("no episodes to train on")
        ks = {e.keypoints.shape[0] for e in episodes}
        if len(ks) != 1:
            raise InputError(f"all episodes must have the same number of keypoints, got {sorted(ks)}")
        self.episodes = list(episodes)
        self.horizon = int(horizon)
        self.n_keypoints = ks.pop()
        self._ep = np.concatenate([np.full(e.length, i) for i, e in enumerate(self.episodes)])
        self._t = np.concatenate([np.arange(e.length) for e in self.episodes])
        # padded action arrays: actions[t : t + H] is always in range
        self._padded = [np.concatenate([e.actions, np.repeat(e.actions[-1:], self.horizon - 1, axis=0)])
                        for e in self.episodes]

    def __len__(self) -> int:
        return int(self._ep.shape[0])

    @property
    def mean_length(self) -> float:
        """Mean episode length in steps: the "total steps" of progress at execution [paper]."""
        return float(np.mean([e.length for e in self.episodes]))

    @property
    def steps(self) -> np.ndarray:
        """(len,) int64 step t of every window within its episode, in window order."""
        return self._t

    def episode_starts(self) -> np.ndarray:
        """(E,) int64 index of each episode's t = 0 window, in episode order."""
        return np.flatnonzero(self._t == 0)

    def window(self, index: int) -> dict[str, np.ndarray]:
        """Sample ``index`` in [0, len): keypoints (K, 3), state (10,), progress (), actions (H, 10)."""
        b = self.gather(np.array([index]))
        return {k: v[0] for k, v in b.items()}

    def gather(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """Windows ``indices`` (B,): keypoints (B, K, 3), state (B, 10), progress (B,), actions (B, H, 10)."""
        eps, ts = self._ep[indices], self._t[indices]
        kp = np.stack([self.episodes[e].keypoints for e in eps])
        st = np.stack([self.episodes[e].states[t] for e, t in zip(eps, ts)])
        pr = np.array([t / self.episodes[e].length for e, t in zip(eps, ts)], dtype=np.float32)
        ac = np.stack([self._padded[e][t:t + self.horizon] for e, t in zip(eps, ts)])
        return {"keypoints": kp, "state": st, "progress": pr, "actions": ac}

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        """``batch_size`` windows drawn uniformly with replacement."""
        return self.gather(rng.integers(0, len(self), size=batch_size))


def episodes_from_dataset(dataset, source: str = "oracle",
                          keypoints: dict[int, np.ndarray] | None = None) -> list[PolicyEpisode]:
    """Policy episodes of an :class:`kdil_studio.data.dataset.EpisodeDataset`.

    Args:
        dataset: the episode store (states and actions are read from it).
        source: "oracle" reads ``keypoints_gt`` of each episode's frame 0; "fine",
            "coarse" or "top1" take the first-frame keypoints from ``keypoints``.
        keypoints: episode index -> (K, 3) matched keypoints of its first frame (a
            matching cache), required unless ``source == "oracle"``.
    """
    out = []
    for i in range(len(dataset)):
        ep = dataset.episode(i)
        if source == "oracle":
            kp = ep.array("keypoints_gt")[0]
        else:
            if keypoints is None or i not in keypoints:
                raise InputError(f"no {source} keypoints for episode {i}; run matching over the dataset first")
            kp = keypoints[i]
        out.append(from_arrays(kp, ep.array("state"), ep.array("action")))
    return out
