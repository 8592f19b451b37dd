"""Shared test set-up: importing kdil_studio first sets its defaults (MUJOCO_GL=egl)
before any test module imports mujoco directly."""

import kdil_studio  # noqa: F401
import pytest


@pytest.fixture
def one_torch_thread():
    """torch on one thread for the test (restored after): on the shared 2-core CI machine
    more threads only contend, and the policy tests' loss sequences are compared exactly."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def rematch_to_the_end(monkeypatch):
    """Closed loop re-matches at every due re-plan to the episode's end: the tests' tiny
    policies close their grippers at once, which would hold the keypoints from the first
    re-plan on (``policy.rollout.GRASP_FRACTION``; the hold has its own test)."""
    from kdil_studio.policy import rollout

    monkeypatch.setattr(rollout, "GRASP_FRACTION", 0.0)
