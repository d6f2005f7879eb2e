"""The experiment's figures: Figs. 2-4 of the paper, our maps beside the paper's own images, and
energy against F1 (across solvers and along their iterations)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...graph.raygraph import RayGraph
from ...viz.plots import (
    UNKNOWN_GREY,
    MapPanel,
    map_image,
    plot_energy_traces,
    plot_map_panels,
    plot_primal_dual,
    pyplot,
    save_figure,
)
from .runs import DD_STEPS, STEP_STUDY_DATASET

FIG4_METHODS = ("ism", "mh", "mh-heat", "bp-sum", "dd", "srmp")  # the paper's columns (+ srmp)
CROP_QUANTILE = 0.01    # Fig. 4 shows where 98 % of the returns fall (1 % cut on every side) ...
CROP_MARGIN_M = 1.0     # ... plus this margin
FIG4_DPI = 200


def returns_box(graph: RayGraph, *, quantile: float = CROP_QUANTILE, margin: float = CROP_MARGIN_M) -> tuple[
        slice, slice]:
    """(rows, cols) of the grid around where all but the outermost `quantile` of the laser returns fall.

    A few long returns (80 m on the Radish logs) stretch the grid far beyond the building;
    Fig. 4 shows the part the returns describe, not the rays' far ends.
    """
    grid = graph.grid
    last = graph.ray_cells[graph.free_ends()[graph.hit]]  # the readings' cells
    if last.size == 0:
        return slice(0, grid.ny), slice(0, grid.nx)
    iy, ix = np.divmod(last, grid.nx)
    pad = int(math.ceil(margin / grid.resolution))
    lo_y, hi_y = np.percentile(iy, [100 * quantile, 100 * (1 - quantile)])
    lo_x, hi_x = np.percentile(ix, [100 * quantile, 100 * (1 - quantile)])
    rows = slice(max(0, int(lo_y) - pad), min(grid.ny, int(math.ceil(hi_y)) + 1 + pad))
    cols = slice(max(0, int(lo_x) - pad), min(grid.nx, int(math.ceil(hi_x)) + 1 + pad))
    return rows, cols


def _cropper(ds):
    g = ds.graph
    rows, cols = returns_box(g)
    x0, y0 = g.grid.origin
    res = g.grid.resolution
    extent = (x0 + cols.start * res, x0 + cols.stop * res, y0 + rows.start * res, y0 + rows.stop * res)
    return (lambda img: img[rows, cols]), extent


def _truth_panel(ds, crop, extent) -> MapPanel:
    g = ds.graph
    return MapPanel("ground truth + trajectory", crop(map_image(ds.truth, np.ones(g.n_cells, bool), g.grid.shape)),
                    extent, ds.trajectory)


def _run_panel(run, crop, extent, shape) -> MapPanel:
    if not run.ok:
        return MapPanel(f"{run.label}: failed", crop(np.full(shape, UNKNOWN_GREY)), extent)
    title = run.label
    if run.quality and "f1" in run.quality:
        title += f"  F1 {run.quality['f1']:.3f}"
    elif run.quality and "within1" in run.quality:
        title += f"  w1 {run.quality['within1']:.3f}"
    return MapPanel(title, crop(run.image), extent)


def fig4_panels(ds, runs) -> list[MapPanel]:
    g = ds.graph
    crop, extent = _cropper(ds)
    if ds.truth is not None:
        first = _truth_panel(ds, crop, extent)
    elif ds.reference is not None:
        first = MapPanel("Radish reference (as-is, unaligned)", ds.reference)
    else:
        first = MapPanel("trajectory (no reference)", crop(np.full(g.grid.shape, UNKNOWN_GREY)), extent, ds.trajectory)
    by_label = {r.label: r for r in runs}
    return [first] + [_run_panel(by_label[m], crop, extent, g.grid.shape) for m in FIG4_METHODS if m in by_label]


def paper_rows(ds, runs) -> list[tuple[str, list[MapPanel]]]:
    """Two rows: the paper's own result images (as its authors saved them, unaligned), and ours."""
    if not ds.paper_images:
        return []
    crop, extent = _cropper(ds)
    by_label = {r.label: r for r in runs}
    theirs, ours = [], []
    for method, image in ds.paper_images:
        theirs.append(MapPanel(f"paper: {method}", image))
        if method == "ground truth":
            ours.append(_truth_panel(ds, crop, extent))
        elif method in by_label:
            ours.append(_run_panel(by_label[method], crop, extent, ds.graph.grid.shape))
        else:
            ours.append(MapPanel(f"{method}: not run", crop(np.full(ds.graph.grid.shape, UNKNOWN_GREY)), extent))
    return [(f"{ds.name}: paper", theirs), (f"{ds.name}: ours", ours)]


def plot_energy_vs_f1(across: dict[str, dict[str, dict]], along: dict[str, list[dict]], along_dataset: str | None,
                      path: Path) -> Path:
    """Left: one panel point per method and dataset (energy above the dataset's best, in %, against F1).
    Right: each solver's F1 against its energy along its iterations on `along_dataset`."""
    fig, (left, right) = pyplot().subplots(1, 2, figsize=(11, 4.2))
    markers = "osD^v<>ph*"
    for i, (name, rows) in enumerate(across.items()):
        ok = {m: v for m, v in rows.items() if v.get("status") == "ok" and "f1" in v}
        if not ok:
            continue
        xs = [max(v["excess_pct"], 1e-4) for v in ok.values()]
        ys = [v["f1"] for v in ok.values()]
        left.scatter(xs, ys, marker=markers[i % len(markers)], label=name)
        for m, x, y in zip(ok, xs, ys):
            left.annotate(m, (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")
    left.set_xscale("log")
    left.set_xlabel("energy above the dataset's best (%, log; 1e-4 = the best)")
    left.set_ylabel("occupied F1 (exact)")
    left.set_title("across solvers", fontsize=10)
    left.grid(True, which="both", alpha=0.3)
    if any(across.values()):
        left.legend(fontsize=7)
    if along:
        best = min(r["energy"] for rows in along.values() for r in rows)
        for method, rows in along.items():
            xs = [max(100.0 * (r["energy"] - best) / abs(best), 1e-4) for r in rows]
            right.plot(xs, [r["f1"] for r in rows], "-o", ms=3, label=method)
        right.set_xscale("log")
        right.invert_xaxis()  # iterations go right: energy falls
        right.legend(fontsize=7)
    right.set_xlabel("energy above the best iterate (%, log, falling to the right)")
    right.set_ylabel("occupied F1 (exact)")
    right.set_title(f"along iterations ({along_dataset or 'not run'})", fontsize=10)
    right.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)


def write_figures(out: Path, outcomes, step_traces: dict[str, np.ndarray], iteration_points: dict,
                  iteration_dataset: str | None) -> dict[str, Path]:
    figures: dict[str, Path] = {}
    if step_traces:
        figures["fig2"] = plot_primal_dual(step_traces, out / "fig2_dd_step_sizes.png",
                                           title=f"DD step sizes, {STEP_STUDY_DATASET}")
    panels = [(o.name, o.traces) for o in outcomes if o.traces]
    if panels:
        figures["fig3"] = plot_energy_traces(panels, out / "fig3_energy_vs_time.png", relative=True)
    rows = [(o.name, o.panels) for o in outcomes if o.panels]
    if rows:
        figures["fig4"] = plot_map_panels(rows, out / "fig4_maps.png", dpi=FIG4_DPI)
    paper = [row for o in outcomes for row in o.paper_rows]
    if paper:
        figures["paper"] = plot_map_panels(paper, out / "paper_comparison.png", dpi=FIG4_DPI)
    across = {o.name: o.rows for o in outcomes if any("f1" in v for v in o.rows.values())}
    if across or iteration_points:
        figures["energy_f1"] = plot_energy_vs_f1(across, iteration_points, iteration_dataset,
                                                 out / "energy_vs_f1.png")
    return figures


__all__ = ["DD_STEPS", "FIG4_METHODS", "fig4_panels", "paper_rows", "returns_box", "write_figures"]
