"""The experiment package's new pieces: energy-quality agreement, the paper's recordings, the
Radish hold-out. (Its older pieces and a whole quick run are in tests/test_regression.py.)"""

import math

import numpy as np
import pytest

from slam_ogm.app.experiment import datasets, scoring
from tests.data import require_data


def test_rank_correlation_against_hand_computed_spearman():
    assert scoring.rank_correlation([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert scoring.rank_correlation([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (1, 2, 3, 4) and (2, 1, 4, 3): d^2 = 1 + 1 + 1 + 1 = 4, rho = 1 - 6*4 / (4*15) = 0.6
    assert scoring.rank_correlation([0.1, 0.2, 0.3, 0.4], [5, 1, 9, 7]) == pytest.approx(0.6)
    # ties share their mean rank: b's ranks (1.5, 1.5, 3); Pearson of (1, 2, 3) with them = sqrt(3)/2
    assert scoring.rank_correlation([1, 2, 3], [7, 7, 9]) == pytest.approx(math.sqrt(3) / 2)
    assert math.isnan(scoring.rank_correlation([1, 2], [1, 2]))
    assert math.isnan(scoring.rank_correlation([1, 2, 3], [5, 5, 5]))


def test_disagreements_are_lower_energy_with_worse_map_beyond_the_slack():
    pts = [("a", 100.0, 0.80), ("b", 101.0, 0.805), ("c", 102.0, 0.90), ("d", 99.0, 0.95)]
    bad = scoring.disagreements(pts, slack=0.01)
    # a (lower energy than c) is worse by 0.10; b vs c by 0.095; a vs b by 0.005 is within the slack
    assert [(x, y) for x, y, _ in bad] == [("a", "c"), ("b", "c")]
    assert bad[0][2] == pytest.approx(0.10)
    rows = {m: {"status": "ok", "energy": e, "f1": f} for m, e, f in pts}
    rows["x"] = {"status": "failed"}
    agree = scoring.energy_quality(rows)
    assert agree["n"] == 4 and len(agree["disagreements"]) == 2
    assert agree["rho"] == pytest.approx(scoring.rank_correlation([100, 101, 102, 99], [0.8, 0.805, 0.9, 0.95]))


def test_the_papers_cave_recording_at_the_papers_cell_size():
    require_data("paper", "cave", "cave-paper.log.gz")
    require_data("stage", "cave.png")
    ds = datasets.paper_dataset("paper-cave")
    assert ds.graph.grid.resolution == pytest.approx(16 / 111) and ds.resolution == ds.graph.grid.resolution
    assert ds.n_scans == 768 and ds.truth.shape == ds.graph.grid.shape
    # poses are in the bitmap frame: the robot stays inside the 16 x 16 m world, on free cells of the truth
    assert np.all((ds.trajectory[:, :2] > 0) & (ds.trajectory[:, :2] < 16))
    iy, ix = ds.graph.grid.world_to_cell(ds.trajectory[:, :2])
    assert not ds.truth[iy, ix].any()
    assert [m for m, _ in ds.paper_images] == [m for m, _ in datasets.PAPER_IMAGES]
    # the rasterised truth counts Stage's boundary wall: cells beyond the bitmap's edge are walls
    x0, y0 = ds.graph.grid.origin
    if x0 < 0:
        assert ds.truth[:, 0].all()


def test_radish_logs_hold_out_every_tenth_scan():
    require_data("radish", "aces-corrected.log.gz")
    ds = datasets.radish_dataset("aces", resolution=0.2)
    assert ds.held.n_scans == 440 // datasets.HOLD_OUT and ds.n_scans == 440 - ds.held.n_scans
    assert "held out" in ds.source


def test_another_model_reaches_every_run_and_the_report_says_so():
    from slam_ogm.app.experiment import report, runs
    from slam_ogm.model.sensor import SensorModel

    gsm = SensorModel("gsm", sigma=0.1)
    assert runs.method_config("dd", budget=1.0, seed=0, model=gsm).model == gsm
    assert runs.method_config("dd", budget=1.0, seed=0).model == runs.PAPER_MODEL
    s = report.settings(budget=1.0, quick=True, resolution=0.1, seed=0, methods=["dd"], model=gsm)
    assert not s["paper_model"] and s["model"]["kind"] == "gsm" and s["model"]["sigma"] == 0.1
    assert report.settings(budget=1.0, quick=True, resolution=0.1, seed=0, methods=["dd"])["paper_model"]


def test_warm_up_runs_under_the_beam_model_on_the_toy_graph():
    from slam_ogm.app.experiment import runs
    from slam_ogm.model.sensor import SensorModel

    assert runs.warm_up(["ism", "bp-max", "dd"], 0, SensorModel("beam")) == {}


@pytest.mark.parametrize("name, bitmap", sorted(datasets.SIMULATED.items()))
def test_the_simulated_datasets_wander_the_stage_bitmaps(name, bitmap):
    """Without the bitmaps the experiment maps stand-ins (the built-in worlds): another dataset under the same
    name. In CI that fails here (require_data) instead of passing on other data."""
    require_data("stage", f"{bitmap}.png")
    ds = datasets.simulated_dataset(name, seconds=2.0, resolution=0.2, seed=0)
    assert ds.source.startswith(f"Stage bitmap {bitmap}.png") and not ds.notes


def test_a_missing_stage_bitmap_is_said_everywhere(tmp_path, monkeypatch, caplog):
    (tmp_path / "stage").mkdir()  # a data root without the bitmaps
    monkeypatch.setenv("SLAM_OGM_DATA", str(tmp_path))
    with caplog.at_level("WARNING", logger=datasets.__name__):
        ds = datasets.simulated_dataset("hospital", seconds=2.0, resolution=0.2, seed=0)
    assert ds.source.startswith("built-in world 'office'") and "standing in for the Stage bitmap" in ds.source
    assert len(ds.notes) == 1 and f"hospital_section.png not found under {tmp_path / 'stage'}" in ds.notes[0]
    assert any("hospital_section.png not found" in r.getMessage() for r in caplog.records)


def test_noisy_caves_carry_their_errors():
    clean = datasets.simulated_dataset("cave", seconds=4.0, resolution=0.2, seed=0)
    posed = datasets.simulated_dataset("cave-posenoise", seconds=4.0, resolution=0.2, seed=0)
    noisy = datasets.simulated_dataset("cave-noise5", seconds=4.0, resolution=0.2, seed=0)
    err = posed.trajectory - clean.trajectory  # the same wander: only the logged poses moved
    assert np.std(err[:, :2]) == pytest.approx(0.02, rel=0.2)
    assert np.degrees(np.std(err[:, 2])) == pytest.approx(0.5, rel=0.2)
    assert np.array_equal(noisy.trajectory, clean.trajectory)
    # 5 % range noise moves returns off the walls: different rays, and the source says which noise
    assert noisy.graph.n_edges != clean.graph.n_edges
    assert "5 %" in noisy.source and "0.02 m" in posed.source


def test_the_paper_options_go_with_pcsm_and_the_beam_model_gets_its_own():
    from slam_ogm.app.experiment import runs
    from slam_ogm.model.sensor import SensorModel

    assert runs.method_options("dd") == {"step": "constant", "alpha": runs.DD_ALPHA}
    assert runs.method_options("dd", SensorModel("beam")) == {"step": "polyak", "warm_start": "bp-max"}
    assert runs.method_options("bp-sum", SensorModel("beam")) == {"warm_sweeps": 5}
    assert runs.method_options("bp-sum") == {}


def test_target_checks_compare_each_solver_with_the_ism():
    ok = {"status": "ok"}
    floor = {"ism": {**ok, "f1": 0.90, "f1_tol1": 0.95}, "dd": {**ok, "f1": 0.93, "f1_tol1": 0.95},
             "bp-max": {**ok, "f1": 0.915, "f1_tol1": 0.97}, "srmp": {"status": "failed"}, "mh": {**ok, "f1": 0.5}}
    assert scoring.target_checks(floor) == [("dd", "f1", 0.93, 0.90, True), ("dd", "f1_tol1", 0.95, 0.95, True),
                                            ("bp-max", "f1", 0.915, 0.90, False),
                                            ("bp-max", "f1_tol1", 0.97, 0.95, True)]
    log = {"ism": {**ok, "within1": 0.60}, "bp-sum": {**ok, "within1": 0.64}, "mh": {**ok, "within1": 0.9},
           "dd": {**ok, "within1": 0.62}}
    assert scoring.target_checks(log) == [("bp-sum", "within1", 0.64, 0.60, True),
                                          ("dd", "within1", 0.62, 0.60, False)]
    assert scoring.target_checks({"dd": {**ok, "f1": 1.0}}) == []


def test_a_fitted_beam_models_runs_take_its_probability_scales(tmp_path):
    """--model beam: each dataset's calibration (the chosen model and the scales of its probabilities) reaches
    every run, so the experiment's held-out AUC scores the probabilities `slam-ogm map --values probability`
    writes, not the raw beliefs."""
    from tqdm import tqdm

    from slam_ogm.app.experiment import main, runs
    from slam_ogm.model.sensor import SensorModel

    ds = datasets.simulated_dataset("cave", seconds=10.0, resolution=0.2, seed=0)
    model, calibration = main._calibrated(ds, SensorModel("beam"), 0)
    assert model.kind in ("beam", "pcsm") and calibration["belief_scale_per_ray"] > 0
    done, _ = runs.run_dataset(ds, ["bp-max"], budget=5.0, seed=0, out=tmp_path, bar=tqdm(disable=True),
                               model=model, calibration=calibration)
    assert done[0].config.calibration["belief_scale_per_ray"] == calibration["belief_scale_per_ray"]
    assert "scale fitted on held-out scans" in done[0].result.info["probabilities"]
