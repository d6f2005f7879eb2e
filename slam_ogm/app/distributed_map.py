"""`slam-ogm map LOG --workers N` and `--scheduler ADDRESS`: the map solved across the worker processes of a dask
`LocalCluster` on this machine, or of an existing Dask cluster; a thin layer over
`distributed.solve.map_on_cluster` (slam_ogm/distributed/README.md)."""

from __future__ import annotations

import contextlib
import os
from dataclasses import replace

from ..core import limits
from ..core.errors import UserError
from ..core.progress import SolverProgress
from ..distributed.methods import DISTRIBUTED_METHODS, NOT_DISTRIBUTED, check_distributable
from ..mapping.config import MappingConfig
from ..solvers import get_method
from .options import bounded

WORKERS = bounded(limits.WORKERS, int)

# One thread a worker process, numba's kernels included: N workers use N cores, whatever the machine has.
THREADS_PER_WORKER = 1

# Seconds to reach a scheduler (dask retries a refused connection until then): an address that does not
# answer is one line after this long, not a wait without end.
CONNECT_SECONDS = 10.0


def add_workers_arg(p) -> None:
    refused = "; ".join(f"{m}: {why}" for m, why in NOT_DISTRIBUTED.items())
    p.add_argument("--workers", type=WORKERS, metavar="N",
                   help=f"solve across N worker processes of a dask LocalCluster on this machine, "
                   f"{THREADS_PER_WORKER} thread each; no process holds the whole ray graph. Methods "
                   f"{', '.join(DISTRIBUTED_METHODS)} (BP: --schedule flood or residual); the others refuse it ({refused}). "
                   "The model is calibrated on this process first, as without --workers")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="solve across the workers of an existing Dask cluster (e.g. tcp://10.0.0.5:8786, what "
                   "'dask scheduler' prints), one tile a worker, as --workers does; the scans are sent from this "
                   "process, so the workers need slam_ogm installed but not the log. A scheduler that does not "
                   f"answer within {CONNECT_SECONDS:g} s is an error")


def distributed_arg(args) -> bool:
    """Whether the command line asks for the map across workers (--workers or --scheduler); both is an error."""
    if args.workers and args.scheduler:
        raise UserError("--workers N starts a cluster on this machine, --scheduler ADDRESS uses one: give one")
    return bool(args.workers or args.scheduler)


@contextlib.contextmanager
def cluster_client(workers: int | None = None, scheduler: str | None = None):
    """A `dask.distributed.Client` of a new LocalCluster of `workers` processes, or of the scheduler at
    `scheduler`; closed (and the local cluster stopped) on leaving."""
    # imported here, not at the top: the command line's start does not load dask and the distributed solve
    from dask.distributed import Client, LocalCluster

    if scheduler is None:
        threads = {"NUMBA_NUM_THREADS": str(THREADS_PER_WORKER), "OMP_NUM_THREADS": str(THREADS_PER_WORKER)}
        with LocalCluster(n_workers=workers, threads_per_worker=THREADS_PER_WORKER, processes=True,
                          dashboard_address=None, env={**os.environ, **threads}) as cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout=CONNECT_SECONDS)
    except Exception as e:  # refused, timed out, a malformed address or a server that is not Dask's: one line
        reason = (str(e).splitlines() or [type(e).__name__])[0][:200]
        raise UserError(f"--scheduler {scheduler}: no Dask scheduler answered ({reason})") from None
    with client:
        yield client


class _ClusterProgress(SolverProgress):
    """The solver's bar with the bytes the tiles have exchanged so far."""

    exchanged = 0

    def add_exchanged(self, n_bytes: int) -> None:
        self.exchanged += n_bytes

    def update(self, iteration: int, energy: float, bound: float):
        super().update(iteration, energy, bound)
        self._bar.set_postfix_str(f"{self._bar.postfix} exchanged {self.exchanged / 1e6:.1f} MB", refresh=True)


def as_run_on_workers(config: MappingConfig) -> MappingConfig:
    """`config` as the tiles run it, for the map's record: BP from zero messages (a tile holds its own rays,
    not a sample of every scan's)."""
    if any(f.name == "start" for f in get_method(config.method).free_fields()):
        return replace(config, options={**config.options, "start": "cold"})
    return config


def solve_on_workers(scans, config: MappingConfig, grid, workers: int | None = None, scheduler: str | None = None):
    """(the `DistributedMap`, its result) of `config` on `scans` across `workers` local worker processes or the
    workers of the Dask scheduler at `scheduler`; the result's info records the tiling and the workers (the
    map's .npz keeps it)."""
    check_distributable(config.method, config.solver_options())  # before any process is started
    from ..distributed.solve import map_on_cluster  # (as dask above: start-up time)

    with cluster_client(workers, scheduler) as client:
        with _ClusterProgress(config.method, config.max_seconds) as bar:
            out = map_on_cluster(client, scans, config, grid=grid, callback=bar.update,
                                 on_exchange=bar.add_exchanged)
    out.result.info["distributed"] = {**out.record(), "cluster": scheduler or f"LocalCluster of {workers} processes"}
    return out, out.result
