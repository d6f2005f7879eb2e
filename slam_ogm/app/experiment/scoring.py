"""Numbers from runs: energies against the best, times to reach it, map quality, and whether
energy and quality agree (rank correlation, pairs where the lower energy has the worse map)."""

from __future__ import annotations

import math

import numpy as np

from ...eval.map_metrics import quality_metrics
from ...solvers import METHODS
from .runs import MethodRun

WITHIN = (0.01, 0.001)  # "seconds to reach within 1 % / 0.1 % of the best energy"
QUALITY_KEYS = ("accuracy", "precision", "recall", "f1", "f1_tol1", "f1_tol2", "within1", "within2", "median_err",
                "n_beams", "auc", "probability_source")
F1_SLACK = 0.01  # "a lower energy never comes with an F1 lower by more than 0.01"


def best_energy(runs: list[MethodRun]) -> float:
    """The lowest energy of any labelling any run saw: returned maps and traced iterates alike."""
    values = []
    for run in runs:
        if run.ok:
            values.append(run.result.energy)
            if len(run.result.trace):
                values.append(float(run.result.trace[:, 3].min()))
    return min(values) if values else math.nan


def seconds_to_reach(result, target: float) -> float:
    """CPU seconds of the first traced iterate with energy <= target; NaN if none did.

    A returned map that reaches it when no traced iterate did (MH's marginal map) counts
    at the end of the run.
    """
    trace = result.trace
    if len(trace):
        reached = np.flatnonzero(trace[:, 3] <= target)
        if reached.size:
            return float(trace[reached[0], 0])
        if result.energy <= target:
            return float(trace[-1, 0])
    return math.nan


def score_runs(dataset, runs: list[MethodRun]) -> dict[str, dict]:
    """One table row per run: energies, bound, gap, times to reach the best, and map quality."""
    best = best_energy(runs)
    rows: dict[str, dict] = {}
    for run in runs:
        if not run.ok:
            rows[run.label] = {"status": "failed", "error": run.error}
            continue
        r = run.result
        trace = r.trace
        row = {
            "status": "ok",
            "energy": float(r.energy),
            "excess_pct": 100.0 * (r.energy - best) / abs(best) if best else math.nan,
            "bound": float(r.bound),
            "gap": float(r.gap),
            "iterations": int(trace[-1, 2]) if len(trace) else 0,
            "cpu_seconds": float(trace[-1, 0]) if len(trace) else 0.0,
            "call_seconds": run.call_seconds,
        }
        for tol in WITHIN:
            row[f"t_within_{tol:g}"] = seconds_to_reach(r, best + tol * abs(best))
        quality = run.quality
        if quality is None and dataset.truth is not None:
            g = dataset.graph
            quality = quality_metrics(r.labels, dataset.truth, g.observed, shape=dataset.truth.shape)
        row.update({k: v for k, v in (quality or {}).items() if k in QUALITY_KEYS})
        rows[run.label] = row
    return rows


def oscillation_pct(trace: np.ndarray) -> float:
    """(max - min) / |min| of the energy over the last half of the trace, in %."""
    if len(trace) < 4:
        return math.nan
    tail = trace[len(trace) // 2:, 3]
    return 100.0 * (tail.max() - tail.min()) / abs(tail.min())


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties sharing their mean rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[order] = np.arange(1, len(x) + 1)
    for value in np.unique(x):
        tie = x == value
        if np.count_nonzero(tie) > 1:
            ranks[tie] = ranks[tie].mean()
    return ranks


def rank_correlation(a, b) -> float:
    """Spearman's rho of two sequences (the Pearson correlation of their ranks); NaN below 3 points
    or when one side is constant."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    if a.size < 3:
        return math.nan
    ra, rb = _ranks(a), _ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return math.nan
    return float(np.corrcoef(ra, rb)[0, 1])


def disagreements(points: list[tuple[str, float, float]], slack: float = F1_SLACK) -> list[tuple[str, str, float]]:
    """Pairs (lower-energy label, higher-energy label, F1 lost) where the lower energy's map has an F1
    lower by more than `slack`. points: [(label, energy, f1)]."""
    out = []
    for la, ea, fa in points:
        for lb, eb, fb in points:
            if ea < eb and fa < fb - slack:
                out.append((la, lb, fb - fa))
    return sorted(out, key=lambda t: -t[2])


def energy_quality(rows: dict[str, dict], key: str = "f1") -> dict:
    """Across the methods of one dataset: rho(energy, F1) and the disagreeing pairs."""
    pts = [(m, v["energy"], v[key]) for m, v in rows.items()
           if v.get("status") == "ok" and key in v and math.isfinite(v[key])]
    return {"n": len(pts), "rho": rank_correlation([p[1] for p in pts], [p[2] for p in pts]),
            "disagreements": disagreements(pts)}


TARGET_METHODS = ("dd", "bp-max", "srmp")  # the solvers held to beating the ISM on every floor plan
TARGET_F1_MARGIN = 0.02                   # ... by this much at tolerance 0, and are not below it at tolerance 1
TARGET_WITHIN_MARGIN = 0.03               # on Radish logs, every forward-model solver's within-one-cell share


def target_checks(rows: dict[str, dict]) -> list[tuple[str, str, float, float, bool]]:
    """The quality targets on one dataset: (method, measure, value, ISM's, met) per solver that ran.
    Floor plans: F1 at tolerance 0 >= ISM + 0.02 and at tolerance 1 >= ISM (DD, BP-max, SRMP);
    Radish logs: held-out within-one-cell share >= ISM + 0.03 (every method but the ISM and MH)."""
    ism = rows.get("ism", {})
    if ism.get("status") != "ok":
        return []
    out = []
    if "f1" in ism:
        for m in TARGET_METHODS:
            r = rows.get(m, {})
            if r.get("status") == "ok":
                out.append((m, "f1", r["f1"], ism["f1"], r["f1"] >= ism["f1"] + TARGET_F1_MARGIN))
                out.append((m, "f1_tol1", r["f1_tol1"], ism["f1_tol1"], r["f1_tol1"] >= ism["f1_tol1"]))
    elif "within1" in ism:
        for m, r in rows.items():
            if _map_solver(m) and r.get("status") == "ok" and "within1" in r:
                out.append((m, "within1", r["within1"], ism["within1"],
                            r["within1"] >= ism["within1"] + TARGET_WITHIN_MARGIN))
    return out


def _map_solver(name: str) -> bool:
    """A method that minimises the forward model's energy (not the ISM, not a sampler)."""
    method = METHODS.get(name)
    return method is not None and method.forward_model and not method.sampler
