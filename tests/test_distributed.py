"""The forward-model map across dask.distributed workers equals the one-process map (issue 27's first cut).

The partition is checked in one process (the tiles' rays together are the whole graph, edge for edge); the
reduction on order-sensitive numbers; the solves on a LocalCluster of 2 worker processes against
`mapping.solve.run_solver` on the whole graph. Every test is bounded: a call a worker does not answer fails
after CALL_SECONDS, and a test that hangs anywhere else fails after TEST_SECONDS.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.distributed.exchange import Exchange
from slam_ogm.distributed.partition import TraceSettings, cut_strips, planned_edges_by_row
from slam_ogm.distributed.solve import map_on_cluster
from slam_ogm.distributed.tile import Tile
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph
from slam_ogm.mapping.solve import run_solver
from slam_ogm.sim.simulator import simulate
from slam_ogm.solvers.ism import ISMOptions, ism_logodds

CALL_SECONDS = 120.0  # one worker call (tracing a tile, one sweep): seconds on this cave
TEST_SECONDS = 300    # a whole test, the kernels' first compilation on a clean machine included


@pytest.fixture(autouse=True)
def bounded_in_time():
    """A test that hangs fails (SIGALRM) instead of blocking CI."""
    def hang(signum, frame):
        raise TimeoutError(f"test did not finish within {TEST_SECONDS} s")

    previous = signal.signal(signal.SIGALRM, hang)
    signal.alarm(TEST_SECONDS)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


@pytest.fixture(scope="module")
def cave():
    return simulate("cave", seconds=20, seed=0, progress=False)


def config_for(method: str) -> MappingConfig:
    # the beam model uncalibrated: what `map` solves with, minus the calibration (not distributed here); BP floods
    return MappingConfig(method=method, resolution=0.1, calibrate=False, choose_model=False, max_iters=30,
                         max_seconds=120.0, options={"schedule": "flood"} if method.startswith("bp") else {})


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  timeout=60) as cluster, distributed.Client(cluster, timeout=60) as client:
        yield client


def test_the_tiles_rays_are_the_whole_graph_edge_for_edge(cave):
    """Three strips balanced by planned edges; each ray traced by exactly one tile, with the whole graph's
    cells, distances and chords, so the tiles' factors are the one-process factors; the ISM's log-odds of
    three tiles are one process's."""
    config = config_for("bp-max")
    whole = build_graph(cave, config)
    grid, settings = whole.grid, TraceSettings.of(cave, config)
    per_row, longest = planned_edges_by_row(cave, grid, settings, (0, cave.n_scans))
    tiling = cut_strips(per_row, 3, longest)
    assert tiling.n_tiles == 3
    assert max(tiling.planned_edges) <= 1.1 * sum(tiling.planned_edges) / 3  # balanced by edges, not by rows
    tiles = [Tile(cave, grid, settings, tiling.rows(t), tiling.dist_scale) for t in range(3)]
    edge_keys = np.concatenate([np.repeat(t.ray_keys, np.diff(t.graph.ray_ptr)) for t in tiles])
    order = np.argsort(edge_keys, kind="stable")  # the rays in the whole graph's order, their edges in theirs
    cells = np.concatenate([t.global_cells[t.graph.ray_cells] for t in tiles])[order]
    np.testing.assert_array_equal(cells, whole.ray_cells)
    for name in ("ray_dist", "ray_chord"):
        np.testing.assert_array_equal(np.concatenate([getattr(t.graph, name) for t in tiles])[order],
                                      getattr(whole, name))
    ray_order = np.argsort(np.concatenate([t.ray_keys for t in tiles]), kind="stable")
    for name in ("hit", "ray_range", "ray_past"):
        np.testing.assert_array_equal(np.concatenate([getattr(t.graph, name) for t in tiles])[ray_order],
                                      getattr(whole, name))
    # the ISM's shared cells replayed in ray order: with three tiles, a cell two of them share has another place
    # among a tile's shared cells than its slot, which the replay must map
    cells = [t.cells() for t in tiles]
    exchange = Exchange(cells, grid.n_cells)
    assert any(not np.array_equal(s, np.arange(s.size)) for s in exchange.slots)
    for t, local in zip(tiles, exchange.local):
        t.share(local)
    options = ISMOptions()
    answers = [t.ism(options) for t in tiles]
    logodds = np.full(grid.n_cells, options.logodds()[4], dtype=np.float32)
    for c, a in zip(cells, answers):
        logodds[c] = a[0]
    logodds[exchange.cells] = exchange.replay_ism([a[1:] for a in answers], options)
    np.testing.assert_array_equal(logodds, ism_logodds(whole, options))


def test_shared_partial_sums_add_in_tile_order():
    """1 + 1e16 - 1e16 is 0 in tile order and 1 in any other: the totals are the tile-ordered sums, sent to
    every tile touching the cell; a cell one tile touches is not exchanged."""
    tile_cells = [np.array([0, 2, 5]), np.array([2, 3]), np.array([2, 4, 5])]
    exchange = Exchange(tile_cells, 6)
    np.testing.assert_array_equal(exchange.cells, [2, 5])
    partial = {0: 1.0, 1: 1e16, 2: -1e16}
    partials = [np.array([partial[t]] + ([7.0] if 5 in c else [])) for t, c in enumerate(tile_cells)]
    totals = exchange.reduce(partials)
    in_tile_order = ((0.0 + 1.0) + 1e16) + -1e16
    assert in_tile_order != 1.0 + (1e16 + -1e16)  # the numbers are order-sensitive
    assert [t.tolist() for t in totals] == [[in_tile_order, 14.0], [in_tile_order], [in_tile_order, 14.0]]


@pytest.mark.parametrize("method, options", [
    ("ism", {}), ("bp-max", {}), ("bp-sum", {}),
    ("bp-max", {"schedule": "residual"}),  # the default: each tile leaves out its own settled rays
    ("dd", {"warm_iters": 2}),  # the beam model's: Polyak's step from BP-max's labels (the distributed BP-max's)
    ("dd", {"warm_start": "none", "primal": "majority"})])  # Polyak's step from DD's own primals alone
def test_two_workers_map_as_one_process(client, cave, method, options):
    config = config_for(method)
    config.options.update(options)
    config.max_iters = 8 if method == "dd" else config.max_iters  # a Polyak step a bit off parts ways by pass 3
    whole = build_graph(cave, config)
    alone = run_solver(whole, config)
    split = map_on_cluster(client, cave, config, grid=whole.grid, timeout=CALL_SECONDS)
    assert len(split.workers) == 2 and split.shared_cells > 0 and min(s[0] for s in split.tile_sizes) > 0
    assert (split.n_rays, split.n_edges) == (whole.n_rays, whole.n_edges)
    np.testing.assert_array_equal(split.observed, whole.observed)
    result = split.result
    assert np.mean(result.labels == alone.labels) >= 0.9999
    assert abs(result.energy - alone.energy) <= 1e-9 * abs(alone.energy)
    assert result.info["stopped_by"] == alone.info["stopped_by"]
    if method == "ism":  # the shared cells' clamped updates are replayed in ray order: the same floats
        np.testing.assert_array_equal(result.marginals, alone.marginals)
    elif method == "dd":  # the same passes: the slaves' ties broke alike, so the bound is the same too
        assert result.info["iterations"] == alone.info["iterations"]
        np.testing.assert_array_equal(result.info["disagreeing"], alone.info["disagreeing"])
        assert abs(result.bound - alone.bound) <= 1e-9 * abs(alone.bound)
    else:  # the shared cells' sums differ from one process's by rounding alone
        assert result.info["iterations"] == alone.info["iterations"]
        np.testing.assert_allclose(result.marginals, alone.marginals, rtol=0, atol=1e-5)


def test_a_worker_killed_mid_solve_stops_it_in_one_line_naming_the_worker(client, cave):
    """SIGKILL to one worker process after the second sweep: the solve stops at once with one line naming the
    lost worker (its tile's messages went with it), and gives no map."""
    pids = client.run(os.getpid)
    victim = sorted(pids)[1]
    killed_at = []

    def kill_after_the_second_sweep(iteration, energy, bound):
        if iteration == 2 and not killed_at:
            os.kill(pids[victim], signal.SIGKILL)
            killed_at.append(time.monotonic())

    try:
        with pytest.raises(UserError, match=f"worker {victim} was lost during tile 1's sweep") as lost:
            map_on_cluster(client, cave, config_for("bp-max"), callback=kill_after_the_second_sweep,
                           timeout=CALL_SECONDS)
        assert killed_at and time.monotonic() - killed_at[0] < 30  # not after CALL_SECONDS
        assert "\n" not in str(lost.value)
    finally:
        client.wait_for_workers(2, timeout=60)  # the nanny starts another: the next tests have their two


@pytest.mark.parametrize("method, options, reason", [
    ("srmp", {}, "sequential by design"), ("mh", {}, "Markov chain"),
    ("bp-max", {"schedule": "random"}, "BP floods")])
def test_methods_that_do_not_distribute_refuse_in_one_line(cave, method, options, reason):
    config = config_for(method)
    config.options.update(options)
    with pytest.raises(UserError, match=reason):
        map_on_cluster(None, cave, config)  # refused before any worker is asked


# ---------------------------------------------------------------------------------------------- the command line

def test_map_help_says_which_methods_take_workers_and_why_the_others_refuse(capsys):
    from slam_ogm.app.cli import main
    from slam_ogm.distributed.methods import DISTRIBUTED_METHODS, NOT_DISTRIBUTED

    with pytest.raises(SystemExit):
        main(["map", "--help"])
    text = " ".join(capsys.readouterr().out.split()).replace("- ", "-")  # argparse wraps after a hyphen too
    assert "--workers N" in text and ", ".join(DISTRIBUTED_METHODS) in text
    for method, reason in NOT_DISTRIBUTED.items():
        assert f"{method}: {reason}" in text


def test_map_workers_with_srmp_is_one_line_and_exit_2(tmp_path):
    run = subprocess.run([sys.executable, "-m", "slam_ogm", "map", str(tmp_path / "any.log"), "--method", "srmp",
                          "--workers", "2", "--out", str(tmp_path / "x")], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "sequential by design" in run.stderr
    assert "Traceback" not in run.stderr and not list(tmp_path.iterdir())


MAP_ARGS = ["--model", "pcsm", "--resolution", "0.1", "--iters", "8", "--seconds", "120", "--schedule", "flood"]


@pytest.fixture(scope="module")
def cave_maps(tmp_path_factory):
    """(folder, the cave's log there; alone.npz and split.npz: its map in one process and with --workers 2)."""
    from slam_ogm.app.cli import main

    folder = tmp_path_factory.mktemp("cave_maps")
    log = folder / "cave.log"
    assert main(["simulate", "--world", "cave", "--seconds", "20", "--out", str(log)]) == 0
    assert main(["map", str(log), *MAP_ARGS, "--out", str(folder / "alone")]) == 0
    assert main(["map", str(log), *MAP_ARGS, "--workers", "2", "--out", str(folder / "split")]) == 0
    return folder, log


def test_map_workers_2_writes_the_one_process_map(cave_maps):
    folder, _ = cave_maps
    alone, split = np.load(folder / "alone.npz"), np.load(folder / "split.npz")
    assert np.mean(alone["labels"] == split["labels"]) >= 0.9999


def _stop(process) -> None:
    """End a process this test started and its children (its own session's group), at once if need be."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=5)


@pytest.fixture
def dask_cluster(tmp_path):
    """The address of a `dask scheduler` and two `dask worker` processes on 127.0.0.1, started as subprocesses
    (the dask command line dask.distributed installs) in a folder of their own, killed whatever the test does."""
    file, workdir = tmp_path / "scheduler.json", tmp_path / "workers"
    workdir.mkdir()
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    dask = [sys.executable, "-m", "dask"]
    processes = []
    try:
        processes.append(subprocess.Popen(dask + ["scheduler", "--host", "127.0.0.1", "--port", "0",
                                                  "--no-dashboard", "--scheduler-file", str(file)],
                                          env=env, cwd=workdir, start_new_session=True,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        for _ in range(2):
            processes.append(subprocess.Popen(dask + ["worker", "--scheduler-file", str(file), "--nthreads", "1",
                                                      "--host", "127.0.0.1", "--no-dashboard", "--memory-limit", "0"],
                                              env=env, cwd=workdir, start_new_session=True,
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        distributed = pytest.importorskip("distributed")
        waited = time.monotonic()
        while not file.exists() and time.monotonic() - waited < 30:
            time.sleep(0.1)
        with distributed.Client(scheduler_file=str(file), timeout=30) as client:
            client.wait_for_workers(2, timeout=30)
            yield client.scheduler.address
    finally:
        for process in processes:
            _stop(process)


def test_map_through_a_scheduler_is_the_workers_2_map(cave_maps, dask_cluster, tmp_path):
    """Two `dask worker` processes, started elsewhere than the log, map it through --scheduler: the scans go from
    the client, and the map is the --workers 2 map, which records the tiling and the cluster."""
    from slam_ogm.app.cli import main

    folder, log = cave_maps
    started = time.monotonic()
    assert main(["map", str(log), *MAP_ARGS, "--scheduler", dask_cluster, "--out", str(tmp_path / "remote")]) == 0
    assert time.monotonic() - started < 60
    remote, split = np.load(tmp_path / "remote.npz"), np.load(folder / "split.npz")
    np.testing.assert_array_equal(remote["labels"], split["labels"])
    record = json.loads(str(remote["result_json"]))["info"]["distributed"]
    assert record["cluster"] == dask_cluster and len(record["workers"]) == 2
    assert record["tiling"] == json.loads(str(split["result_json"]))["info"]["distributed"]["tiling"]


def test_a_scheduler_that_does_not_answer_is_one_line_in_bounded_time(cave_maps, tmp_path):
    from slam_ogm.app.distributed_map import CONNECT_SECONDS

    _, log = cave_maps
    with socket.socket() as s:  # a port nobody listens on: bound, never listening
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
        started = time.monotonic()
        run = subprocess.run([sys.executable, "-m", "slam_ogm", "map", str(log), *MAP_ARGS, "--scheduler", address,
                              "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=120)
    assert time.monotonic() - started < CONNECT_SECONDS + 30
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().count("\n") == 0 and f"--scheduler {address}: no Dask scheduler answered" in run.stderr
    assert not list(tmp_path.iterdir())


WORKER_THREADS_SCRIPT = '''
import numba  # at the top, before the cluster, as the slam-ogm command imports it (slam_ogm.app.cli)
import json

from slam_ogm.app.distributed_map import cluster_client
from slam_ogm.distributed.solve import map_on_cluster
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.sim.simulator import simulate


def threads():
    return numba.config.NUMBA_NUM_THREADS, numba.get_num_threads()


if __name__ == "__main__":
    scans = simulate("cave", seconds=2, seed=0, progress=False)
    config = MappingConfig(method="bp-max", resolution=0.2, calibrate=False, choose_model=False, max_iters=2,
                           max_seconds=60.0, options={"schedule": "flood"})
    with cluster_client(1) as client:
        map_on_cluster(client, scans, config, timeout=CALL_SECONDS)
        print(json.dumps(list(client.run(threads).values())))
'''


def test_local_workers_of_a_script_that_imports_numba_run_its_kernels_on_one_thread(tmp_path):
    """multiprocessing's spawn imports the script first, numba with it, before the nanny sets the worker's
    NUMBA_NUM_THREADS=1: without `distributed.worker` its kernels ran on the parent's 3 threads, and the first
    kernel it compiled after them failed ("Cannot set NUMBA_NUM_THREADS ... once the threads have been launched")."""
    script = tmp_path / "map_on_one_worker.py"
    script.write_text(WORKER_THREADS_SCRIPT.replace("CALL_SECONDS", repr(CALL_SECONDS)))
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path,
                         env={**os.environ, "NUMBA_NUM_THREADS": "3"}, timeout=TEST_SECONDS - 30)
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads(run.stdout.strip().splitlines()[-1]) == [[1, 1]]
