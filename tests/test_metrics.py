"""Map metrics on hand-computed examples, and the Markdown table."""

import math

import numpy as np
import pytest

from slam_ogm.eval.map_metrics import format_metrics_table, map_metrics

TRUTH = np.array([[1, 1, 0],
                  [0, 0, 0],
                  [1, 0, 1]], np.uint8)
LABELS = np.array([[1, 0, 1],
                   [0, 0, 0],
                   [1, 1, 0]], np.uint8)
OBSERVED = np.array([[1, 1, 1],
                     [1, 1, 1],
                     [1, 1, 0]], bool)
# observed cells: TP (0,0) (2,0); FN (0,1); FP (0,2) (2,1); TN (1,0) (1,1) (1,2); (2,2) is unobserved


def test_hand_computed_example():
    m = map_metrics(LABELS, TRUTH, OBSERVED)
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (2, 2, 1, 3)
    assert m["n_observed"] == 8 and m["n_unknown"] == 1 and m["n_evaluated"] == 8
    assert m["accuracy"] == pytest.approx(5 / 8)
    assert m["precision"] == pytest.approx(2 / 4)
    assert m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))  # = 4/7
    # free class: precision tn/(tn+fn) = 3/4, recall tn/(tn+fp) = 3/5
    assert m["f1_free"] == pytest.approx(2 * (3 / 4) * (3 / 5) / (3 / 4 + 3 / 5))


def test_unobserved_cells_do_not_count():
    labels = LABELS.copy()
    labels[2, 2] = 1 - labels[2, 2]
    assert map_metrics(labels, TRUTH, OBSERVED) == map_metrics(LABELS, TRUTH, OBSERVED)
    everything = map_metrics(LABELS, TRUTH, np.ones_like(OBSERVED))
    assert everything["fn"] == 2 and everything["n_unknown"] == 0


def test_flat_and_grid_inputs_agree():
    flat = map_metrics(LABELS.ravel(), TRUTH.ravel(), OBSERVED.ravel())
    mixed = map_metrics(LABELS.ravel(), TRUTH, OBSERVED.astype(np.uint8))
    assert flat == mixed == map_metrics(LABELS, TRUTH, OBSERVED)


def test_no_occupied_cells_gives_nan_scores_of_the_occupied_class():
    zeros = np.zeros(6, np.uint8)
    m = map_metrics(zeros, zeros, np.ones(6, bool))
    assert math.isnan(m["precision"]) and math.isnan(m["recall"]) and math.isnan(m["f1"])
    assert m["accuracy"] == 1.0 and m["f1_free"] == 1.0


def test_predicting_no_wall_where_there_is_one_scores_f1_zero():
    truth = np.array([0, 1, 1, 0], np.uint8)
    m = map_metrics(np.zeros(4, np.uint8), truth, np.ones(4, bool))
    assert math.isnan(m["precision"])  # nothing predicted occupied: precision undefined ...
    assert m["recall"] == 0.0 and m["f1"] == 0.0  # ... but F1 is defined, and a failure
    assert m["accuracy"] == 0.5 and m["f1_free"] == pytest.approx(2 / 3)


def test_nothing_observed():
    m = map_metrics(LABELS, TRUTH, np.zeros_like(OBSERVED))
    assert math.isnan(m["accuracy"]) and math.isnan(m["f1"]) and math.isnan(m["f1_free"])
    assert m["n_observed"] == 0 and m["n_unknown"] == 9


def test_truth_known_mask_restricts_scoring():
    known = np.ones_like(OBSERVED)
    known[0, 1] = False  # drops the only false negative
    m = map_metrics(LABELS, TRUTH, OBSERVED, truth_known=known)
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (2, 2, 0, 3)
    assert m["n_evaluated"] == 7 and m["n_observed"] == 8 and m["recall"] == 1.0


@pytest.mark.parametrize("labels, truth, observed", [
    (np.zeros(9), np.zeros(8), np.ones(9, bool)),
    (np.zeros((3, 3)), np.zeros((1, 9)), np.ones(9, bool)),
    (np.zeros(9), np.zeros(9), np.ones((9, 1), bool)[:8]),
])
def test_shape_mismatch_is_value_error(labels, truth, observed):
    with pytest.raises(ValueError, match="same cells"):
        map_metrics(labels, truth, observed)


def test_non_binary_labels_are_value_error():
    with pytest.raises(ValueError, match="labels must hold only 0 and 1"):
        map_metrics(np.array([0, 2]), np.array([0, 1]), np.ones(2, bool))


def test_table_keeps_present_columns_in_order():
    rows = {
        "ism": {"accuracy": 0.9, "f1": math.nan, "energy": 12.5, "seconds": 0.0123, "tp": 3},
        "dd|lp": {"accuracy": 0.95, "bound": -3, "gap": 0.001},
    }
    assert format_metrics_table(rows) == (
        "| method | accuracy | F1 | energy | bound | gap | CPU s |\n"
        "|:---|---:|---:|---:|---:|---:|---:|\n"
        "| ism | 0.9000 | n/a | 12.5 |  |  | 0.0123 |\n"
        "| dd\\|lp | 0.9500 |  |  | -3 | 0.001 |  |\n")


def test_table_from_metrics_rows():
    m = map_metrics(LABELS, TRUTH, OBSERVED)
    table = format_metrics_table({"ism": m})
    assert table.splitlines()[0] == "| method | accuracy | precision | recall | F1 |"
    assert table.splitlines()[2] == "| ism | 0.6250 | 0.5000 | 0.6667 | 0.5714 |"


# ----------------------------------------------------------------------------------------------
# boundary F1 with a tolerance: hand-built walls whose answer is counted by eye
# ----------------------------------------------------------------------------------------------

from slam_ogm.eval.map_metrics import boundary_f1, dilate, tolerant_f1  # noqa: E402


def _wall_maps():
    """A 7 x 7 world with a vertical true wall in column 3; the map draws it one column off
    (column 4) on rows 0-4 and not at all on rows 5-6, plus a stray wall cell at (6, 0)."""
    truth = np.zeros((7, 7), np.uint8)
    truth[:, 3] = 1
    labels = np.zeros((7, 7), np.uint8)
    labels[0:5, 4] = 1
    labels[6, 0] = 1
    return labels, truth, np.ones((7, 7), bool)


def test_tolerance_zero_is_the_exact_f1():
    m = map_metrics(LABELS, TRUTH, OBSERVED)
    assert boundary_f1(LABELS, TRUTH, OBSERVED, tolerance=0)["f1"] == pytest.approx(m["f1"])
    labels, truth, observed = _wall_maps()
    assert boundary_f1(labels, truth, observed, tolerance=0)["f1"] == 0.0  # no cell on the wall itself


def test_one_cell_of_slack_counts_walls_drawn_one_cell_off():
    labels, truth, observed = _wall_maps()
    b = boundary_f1(labels, truth, observed, tolerance=1)
    # predicted 6: the five in column 4 have the wall beside them, the stray one (6, 0) has not
    assert b["precision"] == pytest.approx(5 / 6)
    # true 7: rows 0-5 have a predicted cell within one (row 5 through the diagonal (4, 4)); row 6 not
    assert b["recall"] == pytest.approx(6 / 7)
    assert b["f1"] == pytest.approx(2 * (5 / 6) * (6 / 7) / (5 / 6 + 6 / 7))
    # two cells reach row 6 from (4, 4) and the stray cell is 3 columns from the wall: precision stays
    b2 = boundary_f1(labels, truth, observed, tolerance=2)
    assert (b2["precision"], b2["recall"]) == (pytest.approx(5 / 6), 1.0)
    f = tolerant_f1(labels, truth, observed)
    assert list(f) == ["f1_tol0", "f1_tol1", "f1_tol2"] and f["f1_tol1"] == pytest.approx(b["f1"])


def test_only_observed_true_walls_must_be_found_and_flat_input_needs_a_shape():
    labels, truth, observed = _wall_maps()
    observed[5:, :] = False  # rows 5-6 unseen: the stray cell and the unfound wall drop out
    b = boundary_f1(labels.ravel(), truth.ravel(), observed.ravel(), tolerance=1, shape=(7, 7))
    assert (b["precision"], b["recall"], b["n_pred"], b["n_true"]) == (1.0, 1.0, 5, 5)
    with pytest.raises(ValueError, match="shape"):
        boundary_f1(labels.ravel(), truth.ravel(), observed.ravel(), tolerance=1)
    with pytest.raises(ValueError, match="tolerance"):
        boundary_f1(labels, truth, observed, tolerance=-1)


def test_dilate_is_the_chebyshev_ball():
    m = np.zeros((6, 5), bool)
    m[2, 1] = True
    iy, ix = np.indices(m.shape)
    for r in range(4):
        assert np.array_equal(dilate(m, r), np.maximum(abs(iy - 2), abs(ix - 1)) <= r), r
