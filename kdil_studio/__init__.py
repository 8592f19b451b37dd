"""kdil-studio: Knowledge-Driven Imitation Learning as an annotation and debugging tool."""

import os

# MuJoCo renders offscreen (EGL; osmesa also works where libosmesa6 is installed). The
# backend is read when mujoco is first imported, by whichever module comes first, so
# the default is set here, before any of them.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
