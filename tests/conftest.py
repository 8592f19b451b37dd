"""Shared test set-up: importing kdil_studio first sets its defaults (MUJOCO_GL=egl)
before any test module imports mujoco directly."""

import kdil_studio  # noqa: F401
