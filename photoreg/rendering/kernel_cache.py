"""Whether numba's on-disk cache holds the compiled kernels: the first run after an install compiles
them (about a minute on two cores), and a user should be told why it is slow."""

from __future__ import annotations

import os


def kernels_on_disk(kernels=None) -> bool:
    """Whether numba's on-disk cache has an entry for each of `kernels` (numba dispatchers made with
    cache=True; default: the renderer's and the refinement's main kernels). False on the first run
    after an install, or after their source changed. Where numba's cache internals are not as expected
    the answer is True: no message is better than a wrong one."""
    if kernels is None:
        from . import jvp, numba_backend, projection

        kernels = [k for k in (numba_backend._forward_kernel, numba_backend._backward_kernel, jvp._jvp_kernel,
                               getattr(projection, "_project_full_kernel", None),
                               getattr(projection, "_project_fd_kernel", None)) if k is not None]
    try:
        return all(os.path.exists(k._cache._cache_file._index_path) for k in kernels)
    except AttributeError:
        return True
