"""Findings: sentences computed from the tables, each a claim of the paper (or a quality target) checked."""

from __future__ import annotations

import math

from .runs import STEP_STUDY_DATASET
from .scoring import F1_SLACK, disagreements, energy_quality, rank_correlation


def _ok_rows(rows: dict[str, dict]) -> dict[str, dict]:
    return {k: v for k, v in rows.items() if v.get("status") == "ok"}


def _pct(a: float, b: float) -> float:
    """How much a is above b, in % of |b|."""
    return 100.0 * (a - b) / abs(b)


def dataset_findings(name: str, rows: dict[str, dict]) -> list[str]:
    ok = _ok_rows(rows)
    if not ok:
        return [f"**{name}**: every method failed."]
    out = []
    ranking = sorted(ok, key=lambda m: ok[m]["energy"])
    out.append(f"**{name}**: lowest final energy: {ranking[0]} ({ok[ranking[0]]['energy']:.8g}); order "
               + " < ".join(ranking) + ".")
    bps = [m for m in ("bp-sum", "bp-max") if m in ok]
    if "dd" in ok and bps:
        bp = min(bps, key=lambda m: ok[m]["energy"])
        d = _pct(ok["dd"]["energy"], ok[bp]["energy"])
        verdict = "DD beats BP" if d < 0 else ("DD ties BP" if d == 0 else "BP beats DD")
        paper = "" if d <= 0 else " (the paper: \"DD outperforms BP in typical cases\"; not so here)"
        out.append(f"{name}: {verdict}: DD {ok['dd']['energy']:.8g} vs {bp} {ok[bp]['energy']:.8g} "
                   f"({d:+.3g} %){paper}.")
    mhs = [m for m in ("mh", "mh-heat") if m in ok]
    modern = [m for m in ("dd", "bp-sum", "bp-max", "srmp") if m in ok]
    if mhs and modern:
        mh = min(mhs, key=lambda m: ok[m]["energy"])
        worst = max(modern, key=lambda m: ok[m]["energy"])
        d = _pct(ok[mh]["energy"], ok[worst]["energy"])
        holds = d > 0
        out.append(f"{name}: best MH run ({mh}, {ok[mh]['energy']:.8g}) is {d:+.3g} % above the worst of "
                   f"{'/'.join(modern)} ({worst}, {ok[worst]['energy']:.8g}): the paper's claim that BP and DD "
                   f"reach lower energies than MH {'holds' if holds else 'does NOT hold'} here.")
    if "mh" in ok and "mh-heat" in ok:
        d = _pct(ok["mh-heat"]["energy"], ok["mh"]["energy"])
        out.append(f"{name}: the heat map changes MH's final energy by {d:+.3g} %.")
    if "dd" in ok and math.isfinite(ok["dd"]["gap"]):
        out.append(f"{name}: DD's relative gap (E - bound) / |E| at the end of the budget: {ok['dd']['gap']:.3g}.")
    reach = {m: v["t_within_0.01"] for m, v in ok.items() if math.isfinite(v["t_within_0.01"])}
    if reach:
        first = min(reach, key=reach.get)
        never = sorted(set(ok) - set(reach))
        out.append(f"{name}: first within 1 % of the best energy: {first} ({reach[first]:.3g} CPU s)"
                   + (f"; never within 1 %: {', '.join(never)}" if never else "") + ".")
    if "ism" in ok and "f1" in ok["ism"]:
        f_ism = ok["ism"]["f1"]
        parts = [f"{m} {ok[m]['f1']:.4f} ({'above' if ok[m]['f1'] > f_ism else 'not above'} ISM)"
                 for m in ("dd", "bp-sum", "bp-max", "srmp", "mh", "mh-heat") if m in ok]
        out.append(f"{name}: occupied-class F1: ISM {f_ism:.4f}; " + ", ".join(parts) + ".")
        tol = [f"{m} {ok[m]['f1_tol1']:.4f}" for m in ("ism", "dd", "bp-sum", "bp-max", "srmp", "mh", "mh-heat")
               if m in ok and "f1_tol1" in ok[m]]
        if tol:
            out.append(f"{name}: F1 with one cell of tolerance: " + ", ".join(tol) + ".")
        if "dd" in ok and "precision" in ok["dd"]:
            out.append(f"{name}: precision / recall of the occupied class: ISM {ok['ism']['precision']:.3f} / "
                       f"{ok['ism']['recall']:.3f}, DD {ok['dd']['precision']:.3f} / {ok['dd']['recall']:.3f}.")
    if "ism" in ok and "within1" in ok["ism"]:
        w_ism = ok["ism"]["within1"]
        parts = [f"{m} {ok[m]['within1']:.3f} ({ok[m]['within1'] - w_ism:+.3f})"
                 for m in ("dd", "bp-sum", "bp-max", "srmp", "mh", "mh-heat") if m in ok and "within1" in ok[m]]
        out.append(f"{name}: held-out beams predicted within one cell: ISM {w_ism:.3f}; " + ", ".join(parts)
                   + " (the target: every forward-model solver >= ISM + 0.03).")
    agree = energy_quality(ok)
    if agree["n"] >= 3:
        worst = agree["disagreements"][:3]
        out.append(f"{name}: energy against F1 across the {agree['n']} methods: Spearman rho {agree['rho']:+.2f} "
                   "(-1: the lower the energy, the better the map); "
                   + (f"{len(agree['disagreements'])} pairs where the lower energy has an F1 lower by more than "
                      f"{F1_SLACK:g}, e.g. " + ", ".join(f"{a} below {b} by {d:.3f}" for a, b, d in worst)
                      if worst else f"no pair where the lower energy has an F1 lower by more than {F1_SLACK:g}")
                   + ".")
    return out


def iteration_findings(dataset: str, points: dict[str, list[dict]]) -> list[str]:
    """Energy against F1 along each solver's iterations (fresh runs stopped after k iterations)."""

    out = []
    for method, rows in points.items():
        if len(rows) < 3:
            continue
        rho = rank_correlation([r["energy"] for r in rows], [r["f1"] for r in rows])
        bad = disagreements([(f"{r['iterations']} it", r["energy"], r["f1"]) for r in rows])
        out.append(f"{dataset}, {method} along its iterations ({', '.join(str(r['iterations']) for r in rows)}): "
                   f"F1 {rows[0]['f1']:.3f} -> {rows[-1]['f1']:.3f}, energy {rows[0]['energy']:.6g} -> "
                   f"{rows[-1]['energy']:.6g}; Spearman rho(energy, F1) {rho:+.2f}"
                   + (f"; the lower energy has the worse map by > {F1_SLACK:g} in {len(bad)} pairs (worst: "
                      f"{bad[0][0]} below {bad[0][1]} by {bad[0][2]:.3f})" if bad else "") + ".")
    return out


def step_findings(step_rows: dict[str, dict]) -> list[str]:
    ok = _ok_rows(step_rows)
    if not ok:
        return []
    by_energy = min(ok, key=lambda k: ok[k]["energy"])
    bounded = {k: v for k, v in ok.items() if math.isfinite(v["bound"])}
    out = [f"Fig. 2 (DD step sizes on {STEP_STUDY_DATASET}): lowest energy with {by_energy} "
           f"({ok[by_energy]['energy']:.8g})"]
    if bounded:
        by_bound = max(bounded, key=lambda k: bounded[k]["bound"])
        out[0] += f", highest bound with {by_bound} ({bounded[by_bound]['bound']:.8g})"
    out[0] += "."
    wobbly = [f"{k} {v['oscillation_pct']:.3g} %" for k, v in ok.items() if math.isfinite(v.get("oscillation_pct",
                                                                                                  math.nan))]
    if wobbly:
        out.append("Spread (max - min) / |E| of the primal energy over the last half of the iterations "
                   "(oscillation): " + ", ".join(wobbly) + ". The paper: too large a step oscillates, too small "
                   "a one converges slowly; compare the late spread and the bounds above.")
    return out
