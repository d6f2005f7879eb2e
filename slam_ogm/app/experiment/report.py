"""REPORT.md: settings, machine, datasets, figures, tables and findings of one experiment run."""

from __future__ import annotations

import dataclasses

from ...eval.map_metrics import format_metrics_table
from .datasets import HOLD_OUT, PAPER_RESOLUTION, QUICK_SIM_SECONDS, SIM_SECONDS
from .figures import CROP_MARGIN_M, FIG4_METHODS
from .findings import _ok_rows, _pct
from .runs import DD_STEPS, ITERATION_POINTS, PAPER_MODEL, STEP_STUDY_DATASET, UNLIMITED_ITERS, method_options
from .scoring import TARGET_F1_MARGIN, TARGET_WITHIN_MARGIN, target_checks

TABLE = (
    ("status", "status", ""),
    ("energy", "final energy", ".8g"),
    ("excess_pct", "above best (%)", ".3g"),
    ("bound", "best bound", ".8g"),
    ("gap", "rel. gap", ".3g"),
    ("t_within_0.01", "t to 1 % (s)", ".3g"),
    ("t_within_0.001", "t to 0.1 % (s)", ".3g"),
    ("iterations", "iterations", "g"),
    ("cpu_seconds", "CPU s", ".3g"),
    ("accuracy", "accuracy", ".4f"),
    ("precision", "precision", ".4f"),
    ("recall", "recall", ".4f"),
    ("f1", "occupied F1", ".4f"),
    ("f1_tol1", "F1 1 cell", ".4f"),
    ("f1_tol2", "F1 2 cells", ".4f"),
    ("within1", "held-out within 1 cell", ".4f"),
    ("within2", "within 2 cells", ".4f"),
    ("median_err", "median error (m)", ".3g"),
    ("auc", "held-out AUC", ".4f"),
)


def settings(*, budget: float, quick: bool, resolution: float, seed: int, methods: list[str], model=None) -> dict:

    m = model or PAPER_MODEL
    return {
        "model": dataclasses.asdict(m), "paper_model": m == PAPER_MODEL,
        "budget_seconds": budget, "quick": quick, "resolution_m": resolution, "seed": seed,
        "simulated_seconds": QUICK_SIM_SECONDS if quick else SIM_SECONDS,
        "methods": methods,
        "method_options": {k: method_options(k, model) for k in methods},
        "max_iters": f"{UNLIMITED_ITERS} (time ends the runs; ism: 1 pass); BP and DD may stop earlier on "
                     "convergence (BP message change < 1e-4, DD all slaves agree / gap closed)",
        "sensor_model": {"kind": m.kind, "hit_last (R1)": m.e_hit_last, "all_free (R2)": m.e_hit_free,
                         "otherwise": m.e_other, "no_return_all_free": m.e_miss_free},
        "occupancy_prior": "none",
        "dd_step_sizes_fig2": list(DD_STEPS),
        "paper_recordings_resolution_m": PAPER_RESOLUTION,
        "radish_hold_out": HOLD_OUT,
        "iteration_points": list(ITERATION_POINTS),
        "cpu_time": "process CPU time (time.process_time) from the solver's start; set-up before its first "
                    "trace row (e.g. MH's chain statistics) is not counted; numba kernels are warmed up first",
    }


def _leading_spread(outcomes: list) -> str:
    """How far apart the two lowest final energies are, per dataset, as text."""
    parts = []
    for o in outcomes:
        energies = sorted(v["energy"] for v in _ok_rows(o.rows).values())
        if len(energies) >= 2:
            parts.append(f"{_pct(energies[1], energies[0]):.2g} % ({o.name})")
    return ", ".join(parts) if parts else "little"


def report_text(summary: dict, outcomes: list, step_rows: dict[str, dict]) -> str:
    """The experiment's REPORT.md: machine, settings, datasets, figures, results, targets and findings."""
    s, mach = summary["settings"], summary["machine"]
    lines = [
        "# Reproduction of Dhiman et al. (ICRA 2014), Figs. 2-4 and a results table",
        "",
        f"Run {summary['started']} to {summary['finished']} ({summary.get('wall_minutes', float('nan')):.1f} min "
        f"wall): `{summary.get('command') or _command(s, outcomes)}`",
        "",
        "## Machine",
        "",
        f"{mach['cpu_count']} CPUs ({mach['processor']}), {mach['platform']}, Python {mach['python']}"
        + (f"; load average at start {', '.join(f'{v:.2f}' for v in mach['load_average_at_start'])}"
           " (the machine is shared: CPU times, not wall times, are compared)" if mach["load_average_at_start"]
           else ""),
        "",
    ]
    lines += _settings_lines(s)
    lines += _dataset_lines(summary, outcomes)
    lines += _figure_lines(s, summary["figures"], outcomes)
    lines += _result_lines(outcomes, step_rows)
    lines += _quality_lines(summary)
    lines += _target_lines(outcomes)
    lines += ["## Findings", "", "Computed from the numbers above (one run per method, one seed).", ""]
    lines += [f"- {f}" for f in summary["findings"]] + [""]
    return "\n".join(lines)


def _settings_lines(s: dict) -> list[str]:
    return [
        "## Settings",
        "",
        f"- budget: {s['budget_seconds']:g} s of wall-clock time per method and dataset (the paper ran 400 s of CPU); "
        f"iteration limit {s['max_iters']}",
        f"- grid: {s['resolution_m']:g} m; simulated runs: {s['simulated_seconds']:g} s of the wander driver, "
        f"seed {s['seed']}",
        (f"- sensor model: PCSM, energies {s['sensor_model']['hit_last (R1)']:g} (all free but the last = R1), "
         f"{s['sensor_model']['all_free (R2)']:g} (all free = R2), {s['sensor_model']['otherwise']:g} (otherwise); "
         f"no-return rays: {s['sensor_model']['no_return_all_free']:g} all free, "
         f"{s['sensor_model']['otherwise']:g} otherwise (the paper does not say how it treats them); "
         f"occupancy prior: {s['occupancy_prior']}" if s.get("paper_model", True) else
         f"- sensor model: {s['model']['kind']} (not the paper's): "
         + ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in s["model"].items())),
        f"- methods: {', '.join(s['methods'])}; options: "
        + ", ".join(f"{k} {v}" for k, v in s["method_options"].items() if v) + " (others: their defaults)",
        f"- Fig. 2 DD step sizes: {', '.join(f'{a:g}' for a in s['dd_step_sizes_fig2'])}",
        f"- the paper's recordings (paper-cave, paper-hospital): at the paper's cell size "
        f"{s['paper_recordings_resolution_m']:.4g} m (16/111), whatever the grid above",
        f"- Radish logs: poses held fixed, every {s['radish_hold_out']}th scan left out of the map and predicted "
        "from it (held-out scan prediction)",
        f"- energy against F1 along iterations: fresh runs stopped after "
        f"{', '.join(str(k) for k in s['iteration_points'])} iterations (sweeps for MH), within the budget",
        f"- CPU time: {s['cpu_time']}",
        "- energy: the forward-model energy (negative log-likelihood) of a labelling, the same function for "
        "every method; ISM: its thresholded map's energy; MH: the trace is the chain's current sample, the "
        "final energy that of its returned map (marginals > 0.5); BP-sum: its final labels, BP-max and DD: "
        "the best labels seen",
        "",
    ]


def _dataset_lines(summary: dict, outcomes: list) -> list[str]:
    lines = [
        "## Datasets",
        "",
        "| dataset | source | scans | measurements | rays | ray-cell edges | grid (cells) | observed cells |",
        "|:---|:---|---:|---:|---:|---:|---:|---:|",
    ]
    for o in outcomes:
        d = o.description
        lines.append(f"| {o.name} | {d['source']} | {d['scans']} | {d['measurements']} | {d['rays']} | "
                     f"{d['edges']} | {d['grid']} at {d['resolution']:g} m | {d['observed_cells']} |")
    lines.append("")
    all_notes = summary["notes"] + [f"{o.name}: {n}" for o in outcomes for n in o.notes]
    if all_notes:
        lines += ["Notes:", ""] + [f"- {n}" for n in all_notes] + [""]
    return lines


def _figure_lines(s: dict, fig: dict, outcomes: list) -> list[str]:
    lines: list[str] = []
    lines += ["## Figures", ""]
    if "fig2" in fig:
        lines += [f"![Fig. 2]({fig['fig2']})", "",
                  f"**Fig. 2** — subgradient DD on {STEP_STUDY_DATASET} with constant step sizes "
                  f"{', '.join(f'{a:g}' for a in DD_STEPS)}: left, primal energy above the lowest energy any of "
                  "these runs found, (E - E_best) / |E_best|; right, the lower bound's distance below it, "
                  "(E_best - bound) / |E_best|; both on log axes against CPU seconds (log).", ""]
    if "fig3" in fig:
        lines += [f"![Fig. 3]({fig['fig3']})", "",
                  "**Fig. 3** — energy against CPU time (log), one panel per dataset. The leading methods' final "
                  f"energies differ by {_leading_spread(outcomes)}, invisible on an absolute axis, so the curves "
                  "are the relative excess over the best energy of any method on that dataset, "
                  "(E - E_best) / |E_best|, on a log axis (values below 1e-7, i.e. the best run itself, sit on "
                  "the 1e-7 floor). Dashed: DD's lower bound, drawn as (E_best - bound) / |E_best|. "
                  "ISM is a single point (one pass).", ""]
    if "fig4" in fig:
        lines += [f"![Fig. 4]({fig['fig4']})", "",
                  "**Fig. 4** — maps, one row per dataset: ground truth with the trajectory (simulated data) or "
                  "the Radish reference rendering shown as-is (its frame is not ours), then "
                  + ", ".join(m for m in FIG4_METHODS if m in s["methods"])
                  + f". Black occupied, white free, grey unobserved; cropped to where 98 % of the laser returns "
                  f"fall (plus {CROP_MARGIN_M:g} m); maps wider than a panel are drawn antialiased, so thin walls "
                  "look grey. Full-resolution maps: `maps/`.", ""]
    if "paper" in fig:
        lines += [f"![paper comparison]({fig['paper']})", "",
                  "**The paper's recordings** — per recording, top: the paper's own result images as its authors "
                  "saved them (ground truth of the observed region, their ISM baseline 'TwoAssumptionAlgo', MH, MH "
                  "with the heat map, BP, DD; unaligned, row 0 at the top as saved); bottom: ours on the same "
                  f"recording at the same cell size ({s['paper_recordings_resolution_m']:.4g} m), same columns "
                  "(our BP is bp-max).", ""]
    if "energy_f1" in fig:
        lines += [f"![energy against F1]({fig['energy_f1']})", "",
                  "**Energy against F1** — left: every method on every dataset with ground truth, its final "
                  "energy above the dataset's best (log) against its exact occupied F1; right: each solver along "
                  "its iterations. If the energy measured map quality, points would fall to the left and rise.",
                  ""]
    return lines


def _result_lines(outcomes: list, step_rows: dict[str, dict]) -> list[str]:
    lines: list[str] = []
    lines += ["## Results", "",
              "Per dataset and method. *above best*: final energy above the lowest energy any method reached on "
              "that dataset; *t to 1 % / 0.1 %*: CPU seconds until a traced iterate came within that fraction of "
              "it (n/a: never); *gap*: (E - bound) / |E|; accuracy, precision, recall, F1 (occupied class): over "
              "observed cells against the rasterised ground truth (simulated data and the paper's recordings); "
              "*F1 1 cell / 2 cells*: the same with that many cells of tolerance (a predicted wall cell is right "
              "when a true wall cell is within r cells, a true one found when a predicted one is); *held-out "
              "within 1 / 2 cells*: share of the held-out scans' returning beams whose range the map predicts "
              "within that many cells (Radish logs; unknown cells free), *median error* of those predictions. "
              "Traces: `traces/<dataset>_<method>.csv`.", ""]
    for o in outcomes:
        lines += [f"### {o.name}", "", format_metrics_table(o.rows, TABLE)]
        failed = {k: v["error"] for k, v in o.rows.items() if v.get("status") == "failed"}
        lines += [f"- {k} failed: `{v}`" for k, v in failed.items()] + ([""] if failed else [])
    if step_rows:
        lines += [f"### DD step sizes ({STEP_STUDY_DATASET}, Fig. 2)", "",
                  format_metrics_table(step_rows, TABLE[:9] + (("oscillation_pct", "late spread (%)", ".3g"),))]
    return lines


def _quality_lines(summary: dict) -> list[str]:
    lines: list[str] = []
    agreement = summary.get("energy_quality") or {}
    if agreement.get("across") or agreement.get("along"):
        lines += ["### Energy and quality", "",
                  "Spearman's rank correlation rho between energy and exact F1 (-1: lower energy always the "
                  "better map, +1: always the worse), and the pairs where the lower energy has an F1 lower by more "
                  "than 0.01 (the target: none).", "",
                  "| where | points | rho(energy, F1) | rho(energy, F1 1 cell) | disagreeing pairs |",
                  "|:---|---:|---:|---:|---:|"]
        for where, a in list(agreement.get("across", {}).items()) + list(agreement.get("along", {}).items()):
            lines.append(f"| {where} | {a['n']} | {a['rho']:+.3f} | {a['rho_tol1']:+.3f} | {a['n_disagreements']} |")
        lines.append("")
    return lines


def _target_lines(outcomes: list) -> list[str]:
    """The map-quality targets, one row per dataset and solver: its figure against the ISM's."""
    rows = [(o.name, c) for o in outcomes for c in target_checks(o.rows)]
    if not rows:
        return []
    lines = ["### Targets", "",
             f"Floor plans: DD, BP-max and SRMP each at least the ISM + {TARGET_F1_MARGIN:g} in F1 at tolerance 0 "
             "and not below it at tolerance 1. Radish logs: every forward-model solver's held-out within-one-cell "
             f"share at least the ISM's + {TARGET_WITHIN_MARGIN:g}.", "",
             "| dataset | method | measure | value | ISM | difference | met |", "|:---|:---|:---|---:|---:|---:|:---|"]
    for name, (method, measure, value, ism, met) in rows:
        lines.append(f"| {name} | {method} | {measure} | {value:.4f} | {ism:.4f} | {value - ism:+.4f} | "
                     f"{'yes' if met else '**no**'} |")
    n_met = sum(c[4] for _, c in rows)
    return lines + ["", f"{n_met} of {len(rows)} met.", ""]


def _command(s: dict, outcomes: list) -> str:
    return (f"slam-ogm experiment --budget {s['budget_seconds']:g}{' --quick' if s['quick'] else ''} "
            f"--resolution {s['resolution_m']:g} --seed {s['seed']} --datasets {','.join(o.name for o in outcomes)} "
            f"--methods {','.join(s['methods'])}")
