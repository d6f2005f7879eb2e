#!/usr/bin/env python3
"""A log mapped in one process and across 1 and 2 dask workers (--workers: other sizes; LocalCluster, one thread each): the figures of
slam_ogm/distributed/README.md's "Measured".

    python scripts/dev/distributed_against_one_process.py ../shared/data/radish/intel-corrected.log.gz bp-max

PCSM at 0.05 m, a fixed number of sweeps (convergence off), so the three runs do the same work. Prints the graph,
each run's solve wall time (from its trace), the tiling, the shared cells, the bytes exchanged a sweep, and the
share of cells and the relative energy against one process. One thread everywhere: NUMBA_NUM_THREADS=1.
"""

import argparse
import os

os.environ["NUMBA_NUM_THREADS"] = "1"  # before numba is imported: one thread in this process as in the workers

import numpy as np  # noqa: E402
from dask.distributed import Client, LocalCluster  # noqa: E402

from slam_ogm.distributed.solve import map_on_cluster  # noqa: E402
from slam_ogm.io.recorded import read_recording  # noqa: E402
from slam_ogm.mapping.config import MappingConfig  # noqa: E402
from slam_ogm.mapping.pipeline import build_graph  # noqa: E402
from slam_ogm.mapping.solve import run_solver  # noqa: E402
from slam_ogm.model.sensor import SensorModel  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log")
    parser.add_argument("method", choices=("ism", "bp-max", "bp-sum", "dd"))
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="the clusters' sizes (default 1 2)")
    parser.add_argument("--sweeps", type=int, default=10)
    parser.add_argument("--resolution", type=float, default=0.05)
    args = parser.parse_args()
    scans = read_recording(args.log, progress=False).scans
    config = MappingConfig(method=args.method, resolution=args.resolution, model=SensorModel(kind="pcsm"),
                           calibrate=False, choose_model=False, max_iters=args.sweeps, converge_tol=0.0,
                           max_seconds=3600.0, options={"schedule": "flood"} if args.method.startswith("bp") else {})
    graph = build_graph(scans, config)
    alone = run_solver(graph, config)
    print(f"one process: {graph.n_rays} rays, {graph.n_edges} edges; solve {alone.trace[-1, 1]:.2f} s", flush=True)
    for workers in args.workers:
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          env={"NUMBA_NUM_THREADS": "1"}) as cluster, Client(cluster) as client:
            out = map_on_cluster(client, scans, config, grid=graph.grid)
        r = out.result
        print(f"{workers} workers: strips {out.tiling.row_bounds}, edges {[s[1] for s in out.tile_sizes]}, "
              f"{out.shared_cells} shared cells, {np.mean(r.info['exchanged_bytes']) / 1e3:.1f} kB exchanged a sweep; "
              f"solve {r.trace[-1, 1]:.2f} s{_exchange_share(r.info)}; labels equal on {np.mean(r.labels == alone.labels):.6f} of the cells, "
              f"energy {abs(r.energy - alone.energy) / abs(alone.energy):.1e} relative from one process", flush=True)


def _exchange_share(info: dict) -> str:
    """BP's share of each sweep's wall time not spent in the slowest tile's work (the exchange and the calls)."""
    if "sweep_seconds" not in info:
        return ""
    share = 1.0 - np.asarray(info["slowest_tile_seconds"]) / np.asarray(info["sweep_seconds"])
    return f" (exchange and calls: {100 * np.median(share):.1f} % of a sweep, median; worst {100 * share.max():.1f} %)"


if __name__ == "__main__":
    main()
