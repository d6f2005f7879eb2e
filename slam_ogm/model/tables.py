"""The kernels' one argument for a graph under a model (`graph_args`), with the rays' energies stored as
tables where that pays, and the forward-model energy of a labelling (`energy`)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..core.workspace import empty
from .factors import RayArgs, check_traced_for, computed_energies, labels_energy, max_ray_length


def energy(graph, model, labels: np.ndarray) -> float:
    """Forward-model energy sum_f theta_f(x_f) of a labelling (N,) of the grid's cells."""
    labels = np.ascontiguousarray(labels, dtype=np.uint8).reshape(-1)
    if labels.shape[0] != graph.n_cells:
        raise ValueError(f"labels have {labels.shape[0]} cells, the graph has {graph.n_cells}")
    return float(labels_energy(graph_args(graph, model, tables=False), labels))  # reads no table


# The GSM's and beam model's per-cell energies cost exp and log near each ray's end, every sweep of every
# solver (beam BP-max 1.49x, SRMP 1.45x, DD 1.57x PCSM's iteration on the built-in cave, one thread); on
# graphs of at least TABLE_MIN_EDGES edges they are computed once and stored as float32 (4 bytes an
# edge), within TABLE_MAX_BYTES: up to about 390 M edges, so that a 600 M-edge DD run (24.5 bytes an edge
# with the graph's 11) stays within 16 GB. PCSM's are constants, and stay computed. Smaller graphs (the
# oracle tests' among them) keep the exact float64 path.
TABLE_MIN_EDGES = 2_000_000


TABLE_MAX_BYTES = 3 * 2**29


def graph_args(graph, model, *, tables: bool | None = None, workspace=None) -> RayArgs:
    """The kernels' argument `ga` for `graph` under `model`; `tables`: store the ray energies (default:
    GSM and BEAM on graphs of TABLE_MIN_EDGES edges or more, within TABLE_MAX_BYTES, or where the graph
    has them already: a spliced graph carries its rays' tables, graph/splice.py), in `workspace`'s
    buffers "tables:*" when one is given (for a graph that is done with before the next is)."""
    check_traced_for(graph, model)
    params = model.params(graph.max_range, graph.grid.resolution)
    ga = RayArgs(params, graph.ray_ptr, graph.ray_cells, graph.hit, graph.ray_range, graph.ray_dist,
                 float(graph.dist_scale), graph.ray_chord, _NO_TABLE, _NO_TABLE)
    key = params.tobytes()
    cache = graph.__dict__.setdefault("_energy_tables", {})
    if tables is None:
        tables = key in cache or tables_pay(graph, model)
    if not tables:
        return ga
    if key not in cache:
        cache.clear()  # one model's tables at a time: a graph is solved under one model
        table = empty(workspace, "tables:edges", graph.n_edges, np.float32)
        free = empty(workspace, "tables:rays", graph.n_rays, np.float32)
        _fill_tables(ga, max_ray_length(graph.ray_ptr), table, free)
        cache[key] = (table, free)
    return ga._replace(table=cache[key][0], table_free=cache[key][1])


_NO_TABLE = np.zeros(0, dtype=np.float32)


def reserve_tables(workspace, n_rays: int, n_edges: int) -> None:
    """Room in `workspace` for the tables `graph_args` makes there for a graph of n_rays rays, n_edges edges."""
    workspace.reserve("tables:edges", n_edges, np.float32)
    workspace.reserve("tables:rays", n_rays, np.float32)


def tables_pay(graph, model) -> bool:
    """Whether `graph_args` stores the ray energies of `graph` under `model` by default: GSM and BEAM (PCSM's
    are three constants) on graphs of TABLE_MIN_EDGES edges or more, within TABLE_MAX_BYTES."""
    return tables_pay_for(graph.n_rays, graph.n_edges, model)


def tables_pay_for(n_rays: int, n_edges: int, model) -> bool:
    """`tables_pay` of a graph of n_rays rays and n_edges edges: what the tiles of a graph split across
    workers decide by, so that each ray reads its energies as it would in the whole graph."""
    return model.kind != "pcsm" and n_edges >= TABLE_MIN_EDGES and 4 * (n_edges + n_rays) <= TABLE_MAX_BYTES


def has_tables(graph, model) -> bool:
    """Whether `graph` holds its ray energies under `model` (graph_args would read them, not fill them)."""
    return model.params(graph.max_range, graph.grid.resolution).tobytes() in graph.__dict__.get("_energy_tables", {})


_TABLE_BLOCK = 4096  # rays a thread fills between two looks at the work queue


@njit(cache=True, parallel=True)
def _fill_tables(ga, max_len, table, free):
    """Every ray's computed energies into its slice of `table` and its A_f into `free` (rays apart: the
    same values on any thread count). Through a float64 buffer: `model_energies` then has one
    specialisation, the solvers'."""
    n_rays = ga.ray_ptr.shape[0] - 1
    for b in prange((n_rays + _TABLE_BLOCK - 1) // _TABLE_BLOCK):
        g = np.empty(max_len)
        for f in range(b * _TABLE_BLOCK, min(n_rays, (b + 1) * _TABLE_BLOCK)):
            start = ga.ray_ptr[f]
            free[f] = computed_energies(ga, f, g)
            for m in range(ga.ray_ptr[f + 1] - start):
                table[start + m] = g[m]
