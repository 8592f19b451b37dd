"""Per-session cache of first-frame matched keypoints for policy training.

``sessions/<name>/matches/policy_<source>.json`` holds, per (dataset, episode, templates
hash, matching version), the (K, 3) keypoints :func:`kdil_studio.policy.observe.observe`
found on that episode's first frame. An entry also records the episode's identity
(instance, seed, length): an entry whose identity differs from the dataset's episode (the
dataset was regenerated), whose templates hash differs (a template file changed) or whose
matching version differs (:data:`kdil_studio.matching.pipeline.VERSION`: the matching
changed) is stale and is recomputed. The file is rewritten atomically (:func:`kdil_studio.io.atomic_write_json`)
after every newly matched episode, so an interrupted matching pass keeps its work.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from kdil_studio.errors import FormatError
from kdil_studio.io import atomic_write_json
from kdil_studio.matching.pipeline import VERSION as MATCHING_VERSION
from kdil_studio.policy.observe import TEMPLATES_DIR, Observer, templates_hash

CACHE_FORMAT = "kdil-policy-matches"
CACHE_VERSION = 1


def cache_path(session_dir: str | Path, source: str) -> Path:
    return Path(session_dir) / "matches" / f"policy_{source}.json"


def _identity(meta: dict) -> dict:
    return {"instance": meta.get("instance"), "seed": meta.get("seed"), "length": meta.get("length")}


def _key(dataset: str, episode: int, thash: str) -> str:
    return f"{dataset}#{episode}#{thash}#matching-v{MATCHING_VERSION}"


def load_cache(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        return {}
    data = json.loads(path.read_text())
    if data.get("format") != CACHE_FORMAT or data.get("version") != CACHE_VERSION:
        raise FormatError(f"{path} is not a kdil-studio policy matches cache (version {CACHE_VERSION})")
    return dict(data.get("entries", {}))


def first_frame_keypoints(session_dir: str | Path, dataset, dataset_name: str, roles: Sequence[str], source: str,
                          templates_dir: str | Path = TEMPLATES_DIR, observer: Observer | None = None,
                          progress: Callable[[int, int], None] | None = None) -> dict[int, np.ndarray]:
    """Episode index -> (K, 3) first-frame keypoints of ``dataset`` for ``source``, cached.

    Args:
        session_dir: the session folder (the cache lives in its ``matches/``).
        dataset: an open :class:`kdil_studio.data.dataset.EpisodeDataset`.
        dataset_name: its path relative to the session folder (the cache key).
        roles: the task's roles (template order).
        source: "top1", "coarse" or "fine" ("oracle" is read from the dataset, uncached).
        observer: a prepared :class:`Observer` for ``source`` (made when missing).
        progress: ``progress(done, total)`` after each episode.
    """
    n = len(dataset)
    if source == "oracle":
        return {i: np.asarray(dataset.episode(i).array("keypoints_gt")[0], np.float32) for i in range(n)}
    path = cache_path(session_dir, source)
    entries = load_cache(path)
    thash = templates_hash(roles, templates_dir)
    out: dict[int, np.ndarray] = {}
    for i in range(n):
        ep = dataset.episode(i)
        ident = _identity(ep.meta)
        k = _key(dataset_name, i, thash)
        entry = entries.get(k)
        if entry is not None and entry.get("identity") == ident:
            out[i] = np.asarray(entry["keypoints"], dtype=np.float32)
        else:
            if observer is None:
                observer = Observer(roles, source, templates_dir=templates_dir)
            kp = np.asarray(observer(ep.frame(0), dataset.cameras), dtype=np.float32)
            out[i] = kp  # float32 -> JSON float -> float32 is exact: cached and fresh runs agree bit for bit
            entries[k] = {"dataset": dataset_name, "episode": i, "source": source, "templates_hash": thash,
                          "matching_version": MATCHING_VERSION, "identity": ident, "keypoints": kp.tolist()}
            atomic_write_json(path, {"format": CACHE_FORMAT, "version": CACHE_VERSION, "entries": entries})
        if progress is not None:
            progress(i + 1, n)
    return out
