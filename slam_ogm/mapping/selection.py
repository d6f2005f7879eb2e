"""The forward model chosen per log: each candidate fitted on the calibration sample, the one whose map
predicts held-out scans best kept.

How well a map predicts scans it was not built from is the measure that exists on every log, and what
localising against the map needs; which model predicts best depends on the log (on real logs the chord
hit shape, on noise-free simulations PCSM). So the choice is made on the log:

1. The calibration sample (every k-th scan, `calibrate.CALIBRATION_RAYS` rays) is split: every
   HOLD_OUT-th of its scans is held out, the others fit and map.
2. Each candidate (CANDIDATES: the beam model's two hit shapes, calibrated on the fitting scans, and
   the paper's PCSM) maps the fitting scans (BP-max, SELECTION_ITERS sweeps, as calibration maps).
3. Each map predicts the held-out scans (`scan_prediction.held_out_prediction`): the candidate with the
   largest share of beams within one cell wins. Shares closer than one standard error of a share
   (1 / sqrt(beams) / 2, sqrt of the largest p(1 - p) / n) are a tie, broken by the held-out readings'
   log-likelihood under one yardstick: the beam mixture fitted to the first candidate's map (`winner_of`).
4. The winner's mixture is fitted again, the held-out scans' rays against its map, and the scales at
   which beliefs read as probabilities are fitted on the same scans (`probability.py`).

The map of the whole log is then made with the winner's model, fitted on the sample: nothing is fitted
twice. `--model` / `--hit-shape` (MappingConfig.choose_model False) skip the choice.
"""

from __future__ import annotations

import math

import numpy as np

from ..eval.scan_prediction import predicted_ranges, prediction_scores
from ..graph.tracing import trace_rays
from ..model.sensor import SensorModel, hit_shape_fields
from ..solvers.bp import sample_beliefs
from .calibrate import (
    CALIBRATION_RAYS,
    CALIBRATION_ROUNDS,
    CALIBRATION_SOLVER,
    Calibration,
    calibrate,
    every_kth_scan,
    log_likelihood,
    refit_mixture,
)
from .config import MappingConfig
from .noise import range_noise
from .probability import conditional_beliefs, fit_scale, held_out_points
from .solve import check_crosses, run_solver

# name -> the candidate's starting model ("normal", "chord": beam model hit shapes, calibrated; "pcsm": the
# paper's, as it is). The first is the yardstick of a tie.
CANDIDATES = ("normal", "chord", "pcsm")
HOLD_OUT = 5  # every 5th scan of the calibration sample judges the candidates
# map-and-fit rounds of each beam candidate: one (the mixture fitted against the ISM's map; the sensor's
# sigma needs no map): the candidate's own map then judges it, and the winner's mixture is fitted again
# against that map, which is what a second round would do
SELECTION_ROUNDS = 1
# the candidates' maps: the calibration's solver and sweeps, whatever the run's method (the choice is of a
# model; the labels of BP-max stop changing within about ten sweeps, and the run's own method may take far
# longer to converge)
SELECTION_ITERS = 10


def candidate_model(name: str) -> SensorModel:
    """The starting model of a candidate of CANDIDATES."""
    if name == "pcsm":
        return SensorModel("pcsm")
    return SensorModel("beam", **hit_shape_fields(name))


def calibration_steps(config: MappingConfig, rounds: int | None = None) -> int:
    """How many times `choose_model` (or calibrate alone) calls its progress callback (`rounds` None: the default)."""
    if not config.choose_model:
        return CALIBRATION_ROUNDS if rounds is None else rounds
    beams = sum(candidate_model(n).kind == "beam" for n in CANDIDATES)
    return beams * (SELECTION_ROUNDS if rounds is None else rounds) + len(CANDIDATES)


def choose_model(scans, grid, config: MappingConfig, *, usable_range: float, rounds: int = SELECTION_ROUNDS,
                 progress=None, max_rays: int = CALIBRATION_RAYS) -> Calibration:
    """The Calibration of the candidate whose map of part of the sample predicts the rest best (module doc);
    its `choice` holds every candidate's scores and the winner, for the map's record."""
    picked = every_kth_scan(scans, max_rays)
    sample = scans.subset(picked)
    noise = range_noise(sample)  # the sensor's, whatever the candidate
    judge = np.zeros(sample.n_scans, bool)
    judge[HOLD_OUT - 1::HOLD_OUT] = True
    if not judge.any() or judge.all():  # fewer than HOLD_OUT scans: judged on the scans they fit (a tiny log)
        judge[:] = True
        fitting, held = sample, sample
    else:
        fitting, held = sample.subset(~judge), sample.subset(judge)
    step = [0]

    def tick(what):
        step[0] += 1
        if progress is not None:
            progress(step[0], what)

    rows, fits = [], []
    graphs = {}  # by overshoot: the candidates whose rays end at their readings (normal, PCSM) share one graph
    for name in CANDIDATES:
        start = candidate_model(name)
        if start.kind == "beam":
            fit = calibrate(fitting, grid, usable_range=usable_range, min_chord=config.min_chord, rounds=rounds,
                            seed=config.seed, model=start, max_rays=fitting.n_rays + 1, noise=noise,
                            progress=lambda k, row, name=name: tick(f"{name}: round {k}"))
        else:
            fit = Calibration(start)
        overshoot = fit.model.overshoot()
        if overshoot not in graphs:
            graphs[overshoot] = trace_rays(fitting, grid, usable_range=usable_range, min_chord=config.min_chord,
                                           overshoot=overshoot)
        graph = graphs[overshoot]
        check_crosses(graph, scans)
        result = run_solver(graph, MappingConfig(method=CALIBRATION_SOLVER, model=fit.model, calibrate=False,
                                                 max_iters=SELECTION_ITERS, seed=config.seed))
        occupied = (result.labels.reshape(-1) == 1) & graph.observed
        measured, predicted = predicted_ranges(held, grid, occupied)
        rows.append({"name": name, **prediction_scores(measured, predicted, grid.resolution)})
        fits.append((fit, measured, predicted, result, graph))
        tick(f"{name}: map")
    yardstick = fits[0][0].model
    z_max = float(yardstick.z_max) if yardstick.kind == "beam" else float(scans.max_range)
    for row, (_, measured, predicted, _, _) in zip(rows, fits):
        d = np.where(np.isfinite(predicted), predicted, np.nan)
        row["log_likelihood"] = (log_likelihood(yardstick, measured, d, np.ones(measured.size, bool), z_max,
                                                grid.resolution) / max(measured.size, 1))
    tie = 0.5 / math.sqrt(max(int(rows[0]["n_beams"]), 1))
    winner = winner_of(rows, tie)
    out, _, _, result, graph = fits[winner]
    if out.model.kind == "beam":  # the winner's mixture fitted again: the held-out scans' rays against its map
        judged = trace_rays(held, grid, usable_range=usable_range, min_chord=config.min_chord,
                            overshoot=out.model.overshoot())
        out.model = refit_mixture(out.model, judged, result.labels, noise)
        out.rounds.append({**out.model.beam_params(), "against": "the candidate's map, on the held-out scans"})
    # the scales of the probabilities beliefs give (probability.py), per ray of the map's graph: BP's own
    # beliefs, and the conditional ones of the methods that end with labels alone
    cells, n_occupied, n_free = held_out_points(held, grid, graph.observed)
    out.belief_scale_per_ray = graph.n_rays * fit_scale(result.state.beliefs[cells], n_occupied, n_free)
    conditional = conditional_beliefs(graph, out.model, result.labels)
    out.conditional_scale_per_ray = graph.n_rays * fit_scale(conditional[cells], n_occupied, n_free)
    out.choice = {"candidates": rows, "winner": rows[winner]["name"], "tie_within": tie,
                  "held_out_scans": int(held.n_scans), "fitting_scans": int(fitting.n_scans),
                  "method": CALIBRATION_SOLVER, "iterations": SELECTION_ITERS}
    # the winner's map of the fitting scans is what a sample start of the whole log's BP-max would make (a map of
    # every k-th scan, as many sweeps): the whole log starts from it instead of mapping a sample again (the bench's
    # 1.7 M-ray log: 2.1 CPU s less, the same held-out beams within one cell to 0.0002)
    beliefs = getattr(result.state, "beliefs", None)
    if beliefs is not None:
        out.start_map = (sample_beliefs(graph, beliefs),
                         {"rays": int(graph.n_rays), "sweeps": int(result.info.get("iterations", 0)),
                          "energy": float(result.energy),
                          "made_by": f"the model choice ({rows[winner]['name']}'s map of its fitting scans)"})
    return out


def winner_of(rows: list[dict], tie: float) -> int:
    """The index of the row with the largest within1; rows within `tie` of it are a tie, which goes to the
    largest log_likelihood."""
    best = max(r["within1"] for r in rows)
    tied = [i for i, r in enumerate(rows) if r["within1"] >= best - tie]
    return max(tied, key=lambda i: rows[i]["log_likelihood"])


def describe_choice(choice: dict) -> str:
    """One line: every candidate's held-out score, the winner marked."""
    parts = [f"{r['name']} {r['within1']:.3f}" + (" (chosen)" if r["name"] == choice["winner"] else "")
             for r in choice["candidates"]]
    return (f"model chosen by held-out prediction (beams within one cell, {choice['held_out_scans']} scans of the "
            f"sample held out): " + ", ".join(parts))
