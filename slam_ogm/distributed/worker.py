"""A worker process's numba as the worker's environment says (NUMBA_NUM_THREADS), before its first kernel runs.

A LocalCluster's nanny sets its worker's environment (`app.distributed_map`: NUMBA_NUM_THREADS=1) once the
process has started, and multiprocessing's spawn imports the parent's main module first: a worker of a script
that imports numba at its top (the `slam-ogm` command) has read numba's config before the nanny's setting, and
numba sizes its thread pool by what it read at its import. Its kernels then ran on every core, and the first kernel
it compiled after they had run (numba reads its config again at each compilation: after any edit of the sources,
which key the cache) failed with "Cannot set NUMBA_NUM_THREADS to a different value once the threads have been
launched". Measured: `bench --distributed` on a fresh cache lost a 723 M-edge run there, after its solve.
"""

from __future__ import annotations

import os

from numba.core import config
from numba.np.ufunc import parallel


def numba_as_environment_says() -> None:
    """numba's config and thread pool size read again from this process's environment; called where a worker's
    work starts (the partition's tasks, a tile's construction), before any kernel has launched the pool."""
    if parallel._is_initialized:  # too late for the pool: the environment made to agree with it, so compiles go on
        os.environ["NUMBA_NUM_THREADS"] = str(parallel.NUM_THREADS)
        config.reload_config()
        return
    config.reload_config()
    parallel.NUM_THREADS = config.NUMBA_NUM_THREADS  # what the pool is launched with: numba read it at its import
