"""A short seeded fuzz of every reader (scripts/dev/fuzz.py runs the long one): UserError or success, nothing else."""

from tests.fuzzing import KINDS, run_cases

SEED = 20261215
N_CASES = 450  # about 15 s; scripts/dev/fuzz.py runs 10,000+


def test_mangled_logs_trajectories_and_maps_give_results_or_one_line_user_errors(tmp_path):
    report = run_cases(SEED, range(N_CASES), tmp_path / "fuzz")
    assert report.n_cases == N_CASES
    assert not report.failures, (report.failures, report.examples)
    for kind in KINDS:  # each reader was reached, and the mangling both broke files and left some readable
        assert report.by_kind[kind]["ok"] > 0 and report.by_kind[kind]["user_error"] > 0, report.by_kind
