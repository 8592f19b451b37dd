"""Limits where values enter from the studio's panels (the command line's are in the corpus):
the Train and Rollout tabs' seeds and counts, and the studio's keypoint names and indices."""

from __future__ import annotations

from pathlib import Path

import pytest

from _hostile import build_world
from kdil_studio.errors import InputError


def test_job_seeds_and_counts_are_bounded(tmp_path: Path) -> None:
    from kdil_studio.studio.jobs import JobManager

    manager = JobManager(build_world(tmp_path) / "sessions" / "s")
    for seed in (-1, 2**31, 10**400, 1.5, True, "0"):
        with pytest.raises(InputError, match="seed"):
            manager.start_train("oracle", 10, seed=seed)
        with pytest.raises(InputError, match="seed"):
            manager.start_rollout("r", 1, seed=seed)
    for episodes in (0, 10**6, 10**400):
        with pytest.raises(InputError, match="episodes"):
            manager.start_rollout("r", episodes)
    assert not (tmp_path / "sessions" / "s" / "runs").exists()


def test_keypoint_names_and_indices_are_bounded(tmp_path: Path) -> None:
    from kdil_studio.session.session import Session
    from kdil_studio.studio.model import Studio

    studio = Studio(Session.open("s", build_world(tmp_path) / "sessions").store)
    studio.set_object("mug")
    before = (tmp_path / "sessions" / "s" / "session.json").read_bytes()
    for name in ("k" * 20_000_000, "k" * 65, "a\nb", "", "   "):
        with pytest.raises(InputError, match="keypoint name"):
            studio.rename_keypoint(0, name)
    for index in (99_999, -1, True, 1.0):
        with pytest.raises(InputError, match="does not exist"):
            studio.rename_keypoint(index, "rim")
    with pytest.raises(InputError):
        studio.set_view(selected_keypoint=99_999)
    for name in ("../../..", "a/b", "t" * 65):
        with pytest.raises(InputError, match="template name"):
            studio.rename_template(name)
    assert (tmp_path / "sessions" / "s" / "session.json").read_bytes() == before
