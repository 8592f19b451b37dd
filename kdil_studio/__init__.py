"""kdil-studio: Knowledge-Driven Imitation Learning as an annotation and debugging tool."""

import os

# MuJoCo renders offscreen (EGL; osmesa also works where libosmesa6 is installed). The
# backend is read when mujoco is first imported, by whichever module comes first, so
# the default is set here, before any of them.
os.environ.setdefault("MUJOCO_GL", "egl")


def _single_thread_numpy_blas() -> None:
    """Run numpy's BLAS (OpenBLAS) on one thread; torch's own BLAS and threads are untouched.

    Every array computation that matters here runs in torch. After any multi-threaded
    numpy product, even the (N, 3) @ (3, 3) of a camera lift, OpenBLAS's idle workers
    spin for about 0.1 s; on a 2-core machine they took the cores from torch's threads
    and the next (K, N) feature similarity ran at 30-70 ms instead of 17 (measured).
    """
    import numpy  # noqa: F401  (loads the BLAS that is limited below)
    from threadpoolctl import ThreadpoolController

    for library in ThreadpoolController().select(user_api="blas").lib_controllers:
        if "torch" not in library.filepath:
            library.set_num_threads(1)


_single_thread_numpy_blas()

__version__ = "0.1.0"
