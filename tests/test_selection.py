"""The forward model chosen per log by held-out prediction (mapping/selection.py)."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.eval.scan_prediction import held_out_prediction
from slam_ogm.graph.tracing import trace_rays
from slam_ogm.mapping.calibrate import CALIBRATION_SOLVER, calibrate
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.noise import range_noise
from slam_ogm.mapping.pipeline import calibrate_model, grid_for
from slam_ogm.mapping.selection import (
    CANDIDATES,
    HOLD_OUT,
    SELECTION_ITERS,
    SELECTION_ROUNDS,
    candidate_model,
    winner_of,
)
from slam_ogm.mapping.solve import run_solver
from slam_ogm.sim.simulator import LaserConfig, simulate

CONFIG = MappingConfig(resolution=0.1, max_iters=20)


@pytest.fixture(scope="module")
def scans():
    return simulate("cave", seconds=10.0, seed=4, laser=LaserConfig(noise_sigma=0.02), progress=False)


@pytest.fixture(scope="module")
def chosen(scans):
    return calibrate_model(scans, CONFIG, grid_for(scans, CONFIG))


def test_every_candidate_is_scored_and_the_best_predictor_wins(chosen):
    choice = chosen.choice
    rows = {r["name"]: r for r in choice["candidates"]}
    assert list(rows) == list(CANDIDATES)
    best = max(r["within1"] for r in rows.values())
    winner = rows[choice["winner"]]
    assert winner["within1"] >= best - choice["tie_within"]
    # a tie goes to the better held-out likelihood
    tied = [r for r in rows.values() if r["within1"] >= best - choice["tie_within"]]
    assert winner["log_likelihood"] == max(r["log_likelihood"] for r in tied)
    # the winner's fitted model is the one the map gets
    assert chosen.model.kind == candidate_model(choice["winner"]).kind
    if chosen.model.kind == "beam":
        assert chosen.model.hit_shape == choice["winner"] and chosen.rounds


def candidate_map(scans, name):
    """A candidate's map recomputed apart: the documented split (every HOLD_OUT-th scan of the sample held out),
    the candidate fitted (SELECTION_ROUNDS rounds, the sample's noise) and mapped (BP-max, SELECTION_ITERS
    sweeps) on the others. Returns (the fitting scans' graph, the map's result, the held-out scans)."""
    n = scans.n_scans  # the sample is every scan: the log is far below CALIBRATION_RAYS
    held = np.zeros(n, bool)
    held[HOLD_OUT - 1::HOLD_OUT] = True
    fitting, judged = scans.subset(~held), scans.subset(held)
    grid = grid_for(scans, CONFIG)
    reach = CONFIG.usable_range_for(scans)
    model = candidate_model(name)
    if model.kind == "beam":
        model = calibrate(fitting, grid, usable_range=reach, min_chord=CONFIG.min_chord, model=model,
                          rounds=SELECTION_ROUNDS, max_rays=fitting.n_rays + 1, noise=range_noise(scans)).model
    graph = trace_rays(fitting, grid, usable_range=reach, min_chord=CONFIG.min_chord, overshoot=model.overshoot())
    result = run_solver(graph, MappingConfig(method=CALIBRATION_SOLVER, model=model, calibrate=False,
                                             max_iters=SELECTION_ITERS))
    return graph, result, judged


@pytest.mark.parametrize("name", ["chord", "pcsm"])
def test_a_candidates_score_is_its_maps_prediction_of_scans_it_was_not_built_from(scans, chosen, name):
    """Recomputed apart (`candidate_map`), its map scored on the held-out scans alone."""
    graph, result, judged = candidate_map(scans, name)
    score = held_out_prediction(judged, graph.grid, result.labels, graph.observed)
    row = next(r for r in chosen.choice["candidates"] if r["name"] == name)
    assert row["within1"] == pytest.approx(score["within1"], abs=1e-12)
    assert row["n_beams"] == score["n_beams"] == int(judged.hit.sum())


def test_the_winners_map_is_what_the_whole_log_starts_from(scans, chosen):
    """Calibration.start_map: each cell's belief in the winner's map (recomputed apart) over the fitting scans'
    edges through it, 0 where they saw nothing (what bp.sample_start makes of a sample of its own)."""
    graph, result, _ = candidate_map(scans, chosen.choice["winner"])
    through = np.bincount(graph.ray_cells, minlength=graph.n_cells)
    want = np.where(through > 0, result.state.beliefs / np.maximum(through, 1), 0.0).astype(np.float32)
    per_cell, what = chosen.start_map
    np.testing.assert_array_equal(per_cell, want)
    assert what["rays"] == graph.n_rays and what["energy"] == result.energy
    assert chosen.choice["winner"] in what["made_by"] and "start_map" not in chosen.summary()


def test_the_best_predictor_wins_and_a_tie_goes_to_the_likelier():
    rows = [{"within1": 0.70, "log_likelihood": -1.0}, {"within1": 0.75, "log_likelihood": -2.0},
            {"within1": 0.748, "log_likelihood": -1.5}]
    assert winner_of(rows, 0.001) == 1  # no tie: the most beams within one cell
    assert winner_of(rows, 0.005) == 2  # 0.748 ties 0.75: the better likelihood
    assert winner_of(rows, 0.1) == 0    # all tie


def test_a_forced_model_is_not_chosen(scans):
    config = MappingConfig(resolution=0.1, max_iters=5, choose_model=False)
    cal = calibrate_model(scans, config, grid_for(scans, config))
    assert not cal.choice and cal.model.kind == "beam" and cal.model.hit_shape == "normal"


def test_model_flags_force_the_choice():
    from slam_ogm.app.cli import build_parser
    from slam_ogm.app.configure import mapping_config

    parser = build_parser()
    assert mapping_config(parser.parse_args(["map", "x.log", "--out", "m"])).choose_model
    for flags in (["--hit-shape", "chord"], ["--model", "pcsm"], ["--model", "beam"]):
        assert not mapping_config(parser.parse_args(["map", "x.log", "--out", "m", *flags])).choose_model, flags
