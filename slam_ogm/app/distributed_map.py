"""`slam-ogm map LOG --workers N`: the map solved across N worker processes of a dask `LocalCluster` on this
machine, a thin layer over `distributed.solve.map_on_cluster` (slam_ogm/distributed/README.md)."""

from __future__ import annotations

import os

from ..core import limits
from ..core.progress import SolverProgress
from ..distributed.methods import DISTRIBUTED_METHODS, NOT_DISTRIBUTED, check_distributable
from ..mapping.config import MappingConfig
from .options import bounded

WORKERS = bounded(limits.WORKERS, int)

# One thread a worker process, numba's kernels included: N workers use N cores, whatever the machine has.
THREADS_PER_WORKER = 1


def add_workers_arg(p) -> None:
    refused = "; ".join(f"{m}: {why}" for m, why in NOT_DISTRIBUTED.items())
    p.add_argument("--workers", type=WORKERS, metavar="N",
                   help=f"solve across N worker processes of a dask LocalCluster on this machine, "
                   f"{THREADS_PER_WORKER} thread each; no process holds the whole ray graph. Methods "
                   f"{', '.join(DISTRIBUTED_METHODS)} (BP flooding: --schedule flood); the others refuse it ({refused}). "
                   "The model is calibrated on this process first, as without --workers")


def solve_on_workers(scans, config: MappingConfig, grid, workers: int):
    """(the `DistributedMap`, its result) of `config` on `scans` across `workers` local worker processes; the
    result's info records the tiling and the workers (the map's .npz keeps it)."""
    check_distributable(config.method, config.solver_options())  # before any process is started
    # imported here, not at the top: the command line's start does not load dask and the distributed solve
    from dask.distributed import Client, LocalCluster

    from ..distributed.solve import map_on_cluster  # (as dask above: start-up time)

    threads = {"NUMBA_NUM_THREADS": str(THREADS_PER_WORKER), "OMP_NUM_THREADS": str(THREADS_PER_WORKER)}
    with LocalCluster(n_workers=workers, threads_per_worker=THREADS_PER_WORKER, processes=True,
                      dashboard_address=None, env={**os.environ, **threads}) as cluster, Client(cluster) as client:
        with SolverProgress(config.method, config.max_seconds) as bar:
            out = map_on_cluster(client, scans, config, grid=grid, callback=bar.update)
    out.result.info["distributed"] = out.record()
    return out, out.result
