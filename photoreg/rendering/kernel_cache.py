"""numba's on-disk kernel cache, and the first run after an install.

The first run compiles every kernel it uses (about a minute on two cores); later runs load them from
numba's cache. A registration needs the renderer's kernels at once (its views) and the refinement's
and the fusion's only later, so on a cold cache `compile_in_background` starts a second process that
compiles those later kernels into the cache (numba writes its files atomically) while this one renders,
matches and verifies; this process then loads them instead of compiling them. The compiled code is
the same whoever compiles it, so the results are too.

    python -m photoreg.rendering.kernel_cache    # compile the later kernels now (what the helper runs)
"""

from __future__ import annotations

import os
import subprocess
import sys


def late_kernels() -> list:
    """The kernels a registration first needs after its views: the helper process compiles these."""
    from . import jvp, numba_backend, projection

    return [k for k in (getattr(projection, "_project_full_kernel", None), jvp._jvp_kernel,
                        getattr(projection, "_project_fd_kernel", None), numba_backend._backward_kernel)
            if k is not None]


def kernels_on_disk(kernels) -> bool:
    """Whether numba's on-disk cache has an entry for each of `kernels` (numba dispatchers made with
    cache=True). False on the first run after an install. An index left from before an edit of the
    kernel's file counts as present (numba then recompiles in this process, as it always did), and so
    does a cache whose internals are not as expected: no message is better than a wrong one."""
    try:
        return all(os.path.exists(k._cache._cache_file._index_path) for k in kernels)
    except AttributeError:
        return True


_STARTED: list = []


def compile_in_background() -> bool:
    """Start a detached process that compiles the refinement's and the fusion's kernels into the cache,
    unless they are there already or this process started one before; True when one was started. Its
    output is discarded; should it fail, this process compiles them itself when it needs them, as it
    would have."""
    if _STARTED or getattr(sys, "frozen", False) or kernels_on_disk(late_kernels()):
        return False  # (a frozen application's executable is not a Python that takes -m)
    _STARTED.append(True)
    try:
        subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    except OSError:
        return False
    return True


def compile_late_kernels() -> None:
    """Compile (or load) the later kernels with the argument types a registration passes them, in the
    order it first needs them: the float64 projection (the refinement's targets), the forward-mode
    compositor, the pose tangents, then the compositor's backward pass (the fusion)."""
    import numpy as np
    import torch

    from ..camera import Camera
    from . import jvp, numba_backend, projection

    g = torch.Generator().manual_seed(0)
    n = projection.FAST_PATH_MIN  # below it, project() takes the torch path
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    cam = Camera(R=torch.eye(3, dtype=torch.float64), t=torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64),
                 fx=20.0, fy=20.0, cx=16.0, cy=12.0, width=32, height=24)
    projection.project(torch.rand(n, 3, generator=g, dtype=torch.float64), q / q.norm(dim=1, keepdim=True),
                       torch.full((n, 3), -3.0, dtype=torch.float64), torch.zeros(n, dtype=torch.float64),
                       torch.rand(n, 1, 3, generator=g, dtype=torch.float64), cam)
    # the forward-mode compositor on an empty tile list (its types as composite_jvp_at passes them)
    m, P, w, h = 4, 7, 16, 16
    f = np.zeros
    jvp._jvp_kernel(f((m, 2)), f((m, 3)), f((m, 3)), f(m), f(m), f((m, 2)), f((P, m, 2)), f((P, m, 3)), f((P, m, 3)),
                    f((P, m)), f(2, np.int64), f(0, np.int64), w, h, 1, 1, jvp.TILE, np.full((h, w), -1, np.int64),
                    f((0, 5)), f((0, P, 5)), f(m, np.uint8))
    Rs = np.broadcast_to(np.eye(3), (P + 1, 3, 3)).copy()
    ts = np.tile([0.0, 0.0, 4.0], (P + 1, 1))
    projection.project_pose_tangents(np.random.default_rng(0).random((m, 3)), np.broadcast_to(np.eye(3), (m, 3, 3)),
                                     np.zeros((m, 1, 3)), Rs, ts, np.ones(P + 1),
                                     projection.intrinsics_of(cam), near=0.01, step=1e-6)
    numba_backend.warmup()


if __name__ == "__main__":
    compile_late_kernels()
