"""Map quality against ground truth, scored on the cells the data says anything about.

Cells no ray touched are excluded: every method leaves them at the prior, so
counting them would reward or punish all methods alike and hide the differences.

Undefined ratios are NaN, never 0 or 1: precision with no predicted occupied cell,
recall with no truly occupied cell, and F1 when there is neither (tp = fp = fn = 0).
A score of 0 would claim a failure and 1 a success on a class that is not there.
F1 = 2 tp / (2 tp + fp + fn) is defined as soon as either side has an occupied
cell, so "predicted nothing, truth has walls" gives F1 = 0, as it should.

`boundary_f1` forgives walls drawn a cell or two off: a wall cell found within r cells
(Chebyshev distance, the square of side 2r + 1) of its counterpart counts. At r = 0 it is
the exact F1 of `map_metrics`.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np


def _ratio(num: int, den: int) -> float:
    return num / den if den else math.nan


def _binary(arr: np.ndarray, name: str) -> np.ndarray:
    if arr.dtype != bool and np.any((arr != 0) & (arr != 1)):
        raise ValueError(f"{name} must hold only 0 and 1")
    return arr.astype(bool)


def _flatten_alike(**arrays: np.ndarray) -> dict[str, np.ndarray]:
    """Ravel arrays that describe the same cells: equal sizes, and equal shapes where more than 1-D."""
    arrays = {k: np.asarray(v) for k, v in arrays.items() if v is not None}
    sizes = {k: a.size for k, a in arrays.items()}
    grids = {k: a.shape for k, a in arrays.items() if a.ndim > 1}
    if len(set(sizes.values())) > 1 or len(set(grids.values())) > 1:
        shapes = ", ".join(f"{k} {a.shape}" for k, a in arrays.items())
        raise ValueError(f"map arrays must describe the same cells, got {shapes}")
    return {k: a.reshape(-1) for k, a in arrays.items()}


def map_metrics(labels: np.ndarray, truth: np.ndarray, observed: np.ndarray, *,
                truth_known: np.ndarray | None = None) -> dict[str, float | int]:
    """Confusion counts and scores of `labels` (1 = occupied) against `truth`, over observed cells.

    labels, truth, observed: (N,) or (ny, nx); flat and 2-D arrays may be mixed (row-major).
    truth_known: optional mask of cells where the truth is defined (e.g. a reference map's
    known cells); cells outside it are not scored either.

    Returns accuracy, precision, recall, f1 (occupied class), f1_free, tp, fp, fn, tn,
    n_observed (cells any ray touched), n_unknown (cells none touched), n_evaluated.
    """
    a = _flatten_alike(labels=labels, truth=truth, observed=observed, truth_known=truth_known)
    pred = _binary(a["labels"], "labels")
    true = _binary(a["truth"], "truth")
    obs = a["observed"].astype(bool)
    scored = obs & a["truth_known"].astype(bool) if "truth_known" in a else obs
    p, t = pred[scored], true[scored]
    tp = int(np.count_nonzero(p & t))
    fp = int(np.count_nonzero(p & ~t))
    fn = int(np.count_nonzero(~p & t))
    tn = int(np.count_nonzero(~p & ~t))
    n_obs = int(np.count_nonzero(obs))
    return {
        "accuracy": _ratio(tp + tn, tp + fp + fn + tn),
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn),
        "f1_free": _ratio(2 * tn, 2 * tn + fn + fp),  # the free class: its positives are our tn
        "tp": tp, "fp": fp, "fn": fn, "tn": tn,
        "n_observed": n_obs,
        "n_unknown": int(obs.size - n_obs),
        "n_evaluated": tp + fp + fn + tn,
    }


TOLERANCES = (0, 1, 2)  # cells of slack of the tolerant F1 columns (f1_tol0, f1_tol1, f1_tol2)


def dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """Cells within Chebyshev distance r of a True cell of the 2-D `mask` (a square dilation).

    Separable: a running OR along rows, then along columns, each by 2r shifted views (O(r) array ops).
    """
    out = np.asarray(mask, dtype=bool)
    if r <= 0:
        return out.copy()
    for axis in (0, 1):
        n = out.shape[axis]
        grown = out.copy()
        for d in range(1, min(r, n - 1) + 1):
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis], hi[axis] = slice(0, n - d), slice(d, n)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def boundary_f1(labels: np.ndarray, truth: np.ndarray, observed: np.ndarray, *, tolerance: int = 0,
                shape: tuple[int, int] | None = None) -> dict[str, float | int]:
    """Occupied-class F1 with `tolerance` cells of slack, over observed cells.

    A predicted wall cell (observed and occupied) is right when a true wall cell lies within
    `tolerance` cells of it (anywhere: a wall just beyond the observed region still counts);
    a true wall cell in an observed place is found when a predicted wall cell lies within
    `tolerance`. precision = right / predicted, recall = found / true, F1 their harmonic mean.

    labels, truth, observed: (ny, nx), or flat with `shape` (ny, nx).
    Returns precision, recall, f1 (NaN where undefined, as `map_metrics`), n_pred, n_true.
    """
    if tolerance < 0 or int(tolerance) != tolerance:
        raise ValueError(f"tolerance must be a whole number of cells >= 0, got {tolerance}")
    a = _flatten_alike(labels=labels, truth=truth, observed=observed)
    if shape is None:
        grids = [np.asarray(v).shape for v in (labels, truth, observed) if np.asarray(v).ndim == 2]
        if not grids:
            raise ValueError("boundary_f1 needs 2-D arrays or a shape (ny, nx)")
        shape = grids[0]
    obs = a["observed"].astype(bool).reshape(shape)
    pred = _binary(a["labels"], "labels").reshape(shape) & obs
    true = _binary(a["truth"], "truth").reshape(shape)
    true_seen = true & obs
    n_pred = int(np.count_nonzero(pred))
    n_true = int(np.count_nonzero(true_seen))
    right = int(np.count_nonzero(pred & dilate(true, tolerance)))
    found = int(np.count_nonzero(true_seen & dilate(pred, tolerance)))
    precision, recall = _ratio(right, n_pred), _ratio(found, n_true)
    if n_pred == 0 and n_true == 0:
        f1 = math.nan
    elif right == 0 or found == 0:
        f1 = 0.0
    else:
        f1 = 2 * precision * recall / (precision + recall)
    return {"precision": precision, "recall": recall, "f1": f1, "n_pred": n_pred, "n_true": n_true}


def tolerant_f1(labels: np.ndarray, truth: np.ndarray, observed: np.ndarray, *,
                shape: tuple[int, int] | None = None, tolerances: tuple[int, ...] = TOLERANCES) -> dict[str, float]:
    """{"f1_tol0": ..., "f1_tol1": ..., "f1_tol2": ...}: `boundary_f1` at each tolerance."""
    return {f"f1_tol{r}": boundary_f1(labels, truth, observed, tolerance=r, shape=shape)["f1"] for r in tolerances}


def quality_metrics(labels: np.ndarray, truth: np.ndarray, observed: np.ndarray, *,
                    shape: tuple[int, int]) -> dict[str, float | int]:
    """`map_metrics` and the tolerant F1 columns in one row (what demo, run and experiment report)."""
    return {**map_metrics(labels, truth, observed), **tolerant_f1(labels, truth, observed, shape=shape)}


# (key in a row, column header, format)
TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("accuracy", "accuracy", ".4f"),
    ("precision", "precision", ".4f"),
    ("recall", "recall", ".4f"),
    ("f1", "F1", ".4f"),
    ("f1_tol1", "F1 (1 cell)", ".4f"),
    ("f1_tol2", "F1 (2 cells)", ".4f"),
    ("within1", "within 1 cell", ".4f"),
    ("within2", "within 2 cells", ".4f"),
    ("energy", "energy", ".6g"),
    ("bound", "bound", ".6g"),
    ("gap", "gap", ".3g"),
    ("seconds", "CPU s", ".3g"),  # the process's CPU time: above the wall-clock budget on 2 threads
)


def _cell(value: Any, fmt: str) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)) and fmt.endswith("g"):
        return str(int(value))
    if isinstance(value, (int, float, np.integer, np.floating)):
        return "n/a" if math.isnan(value) else format(float(value), fmt)
    return str(value).replace("|", "\\|")


def format_metrics_table(rows: Mapping[str, Mapping[str, Any]],
                         columns: tuple[tuple[str, str, str], ...] = TABLE_COLUMNS) -> str:
    """A Markdown table, one row per method, with those `columns` that at least one row has.

    NaN prints as "n/a" (an undefined score), a key missing from one row as an empty cell.
    """
    present = [c for c in columns if any(c[0] in row for row in rows.values())]
    header = ["method"] + [title for _, title, _ in present]
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join([":---"] + ["---:"] * len(present)) + "|"]
    for method, row in rows.items():
        cells = [_cell(str(method), "")] + [_cell(row.get(key), fmt) for key, _, fmt in present]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
