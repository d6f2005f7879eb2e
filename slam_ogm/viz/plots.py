"""Figures (matplotlib, no screen needed): maps side by side, trajectories, energy traces."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_output


def pyplot():
    """matplotlib.pyplot on the Agg backend (no screen), imported on first use: a second or more of every
    command's start that writes no figure (`slam-ogm map` draws its PNG without it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt

UNKNOWN_GREY = 205 / 255


def map_image(labels: np.ndarray, observed: np.ndarray, shape) -> np.ndarray:
    """Grey levels as map_server draws them: occupied black, free white, unknown grey."""
    img = np.where(np.asarray(labels).reshape(shape) > 0, 0.0, 1.0)
    return np.where(np.asarray(observed).reshape(shape), img, UNKNOWN_GREY)


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)
    return path


def plot_map_rows(rows: list[tuple[str, list[tuple[str, np.ndarray]]]], extents: list, path, *,
                  trajectories: list | None = None, panel_size: float = 3.0) -> Path:
    """A grid of grey-level maps: one row per dataset, one column per method.

    rows: [(row name, [(column title, image (ny, nx) in [0, 1]), ...]), ...]; the first
    column of a row gets that row's trajectory drawn on it when one is given.
    """
    n_rows = len(rows)
    n_cols = max(len(cols) for _, cols in rows)
    fig, axes = pyplot().subplots(n_rows, n_cols, figsize=(panel_size * n_cols, panel_size * n_rows), squeeze=False)
    for r, (row_name, cols) in enumerate(rows):
        for c in range(n_cols):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(cols):
                ax.axis("off")
                continue
            title, img = cols[c]
            ax.imshow(img, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extents[r], interpolation="nearest")
            if c == 0 and trajectories is not None and trajectories[r] is not None:
                t = trajectories[r]
                ax.plot(t[:, 0], t[:, 1], "-", color="tab:red", lw=0.6)
            ax.set_title(title, fontsize=9)
            if c == 0:
                ax.set_ylabel(row_name, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_energy_traces(panels: list[tuple[str, dict]], path, *, relative: bool = True) -> Path:
    """Energy against CPU time, one panel per dataset; dashed lines are lower bounds.

    panels: [(dataset name, {method: trace (R, 5) of (cpu s, wall s, iteration, energy, bound)}), ...].
    With `relative`, energies are drawn as (E - E_best) / |E_best| on a log axis so that methods
    differing in the fourth digit stay apart.
    """
    fig, axes = pyplot().subplots(1, len(panels), figsize=(5.2 * len(panels), 4.0), squeeze=False)
    for ax, (name, traces) in zip(axes[0], panels):
        finite = [t[:, 3].min() for t in traces.values() if len(t)]
        best = min(finite) if finite else 0.0
        bounds = [np.nanmax(t[:, 4]) for t in traces.values() if len(t) and np.isfinite(t[:, 4]).any()]
        floor = max(bounds) if bounds else -math.inf
        for method, t in traces.items():
            if not len(t):
                continue
            x = np.maximum(t[:, 0], 1e-3)
            if relative:
                y = np.maximum((t[:, 3] - best) / abs(best), 1e-7)
                line, = ax.plot(x, y, label=method, lw=1.2, marker="." if len(t) < 3 else None)
                if np.isfinite(t[:, 4]).any():
                    yb = np.maximum((best - t[:, 4]) / abs(best), 1e-7)
                    ax.plot(x, yb, "--", color=line.get_color(), lw=0.9, label=f"{method} bound (below best)")
            else:
                line, = ax.plot(x, t[:, 3], label=method, lw=1.2)
                if np.isfinite(t[:, 4]).any():
                    ax.plot(x, t[:, 4], "--", color=line.get_color(), lw=0.9, label=f"{method} bound")
        ax.set_xscale("log")
        if relative:
            ax.set_yscale("log")
            ax.set_ylabel("(E - E_best) / |E_best|  (bounds: (E_best - bound) / |E_best|)")
        else:
            ax.set_ylabel("energy")
        ax.set_xlabel("CPU seconds")
        title = name if not math.isfinite(floor) else f"{name} (E_best {best:.6g})"
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return save_figure(fig, path)


# ----------------------------------------------------------------------------------------------
# Experiment figures (paper Figs. 2 and 4)
# ----------------------------------------------------------------------------------------------

@dataclass
class MapPanel:
    """One map of a figure. extent None: the image's own pixel coordinates (an unaligned reference)."""

    title: str
    image: np.ndarray                  # (h, w) grey levels in [0, 1]; row 0 at the bottom (origin="lower")
    extent: tuple | None = None        # (xmin, xmax, ymin, ymax) in metres
    trajectory: np.ndarray | None = None  # (T, >= 2) x, y drawn over the map


def plot_map_panels(rows: list[tuple[str, list[MapPanel]]], path, *, panel_width: float = 3.0,
                    dpi: int = 150) -> Path:
    """Like `plot_map_rows`, but every panel has its own extent and rows are as tall as their maps.

    Maps much larger than the panel are drawn antialiased, so one-cell walls stay visible
    as grey instead of vanishing between the sampled pixels.
    """
    n_rows = len(rows)
    n_cols = max(len(cols) for _, cols in rows)
    aspects = []
    for _, cols in rows:
        ratios = [_panel_aspect(p) for p in cols]
        aspects.append(float(np.clip(max(ratios), 0.25, 1.6)))
    fig = pyplot().figure(figsize=(panel_width * n_cols, panel_width * sum(aspects) + 0.35 * n_rows))
    spec = fig.add_gridspec(n_rows, n_cols, height_ratios=aspects)
    for r, (row_name, cols) in enumerate(rows):
        for c in range(n_cols):
            ax = fig.add_subplot(spec[r, c])
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(cols):
                ax.axis("off")
                continue
            panel = cols[c]
            h, w = panel.image.shape[:2]
            extent = panel.extent if panel.extent is not None else (0, w, 0, h)
            ax.imshow(panel.image, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent,
                      interpolation="antialiased", interpolation_stage="rgba")
            if panel.trajectory is not None:
                ax.plot(panel.trajectory[:, 0], panel.trajectory[:, 1], "-", color="tab:red", lw=0.6)
                ax.set_xlim(extent[0], extent[1])  # the map's frame, wherever the trajectory strays
                ax.set_ylim(extent[2], extent[3])
            ax.set_title(panel.title, fontsize=8)
            if c == 0:
                ax.set_ylabel(row_name, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, dpi=dpi)


def _panel_aspect(panel: MapPanel) -> float:
    if panel.extent is None:
        h, w = panel.image.shape[:2]
        return h / w
    x0, x1, y0, y1 = panel.extent
    return (y1 - y0) / (x1 - x0)


def _relative_floor(values: list[np.ndarray], default: float = 1e-7) -> float:
    """A log-axis floor a decade below the smallest positive value, so zero (the best run) shows at the bottom."""
    positive = [v[v > 0] for v in values]
    smallest = min((float(p.min()) for p in positive if p.size), default=None)
    return default if smallest is None else 10 ** (math.floor(math.log10(smallest)) - 1)


def plot_primal_dual(traces: dict[str, np.ndarray], path, *, title: str) -> Path:
    """Energy (left) and lower bound (right) of several runs of a dual method against CPU time.

    traces: {label: trace (R, 5) of (cpu s, wall s, iteration, energy, bound)}, e.g. one per
    DD step size. Both panels are relative to the lowest energy E_best of any run, on log
    axes: left (E - E_best) / |E_best|, right (E_best - bound) / |E_best|; the run that
    found E_best reaches the bottom of the left panel.
    """
    traces = {k: t for k, t in traces.items() if len(t)}
    best = min((float(t[:, 3].min()) for t in traces.values()), default=0.0)
    scale = abs(best) if best else 1.0
    excess = {k: (t[:, 3] - best) / scale for k, t in traces.items()}
    deficit = {k: (best - t[:, 4]) / scale for k, t in traces.items()}
    fig, (left, right) = pyplot().subplots(1, 2, figsize=(10.4, 4.0))
    for ax, series, floor_of, ylabel in (
            (left, excess, excess, "(E - E_best) / |E_best|"),
            (right, deficit, deficit, "(E_best - bound) / |E_best|")):
        floor = _relative_floor([v[np.isfinite(v)] for v in floor_of.values()])
        for label, y in series.items():
            x = np.maximum(traces[label][:, 0], 1e-3)
            keep = np.isfinite(y)
            if keep.any():
                ax.plot(x[keep], np.maximum(y[keep], floor), lw=1.1, label=label)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("CPU seconds")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    left.set_title(f"{title}: primal energy (E_best {best:.7g})", fontsize=10)
    right.set_title(f"{title}: lower bound", fontsize=10)
    right.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return save_figure(fig, path)
