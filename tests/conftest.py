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
