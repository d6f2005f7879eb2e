"""Every walk-through in scripts/examples/ (and scripts/scan_to_map.py) runs to the end and prints what it promises.

Each file runs as a user would run it, `python FILE ARGS` in an empty folder, with arguments that
keep it short. A file in scripts/examples/ without an entry in RUNS fails here: a new example
says here what it must print.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from slam_ogm.io.locate import find_data

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "scripts" / "examples"
TIMEOUT = 900  # s: a first run after a change compiles numba's kernels (minutes on a loaded 2-core machine)

NUMBER = r"-?\d+\.\d+"


def _radish_args(tmp: Path) -> list[str]:
    """The intel log when the data root has it (the example's default), else a simulated CARMEN log."""
    if find_data("radish", "intel-corrected.log.gz") is not None:
        return ["--scans", "200", "--seconds", "3"]
    from slam_ogm.io.carmen.writer import write_carmen
    from slam_ogm.sim.simulator import simulate

    log = tmp / "sim.log"
    write_carmen(log, simulate("cave", seconds=10, seed=0, progress=False))
    return ["--log", str(log), "--seconds", "3"]


# file -> (arguments given the run's folder, patterns every one of which must be in its output, files it writes)
RUNS = {
    "map_radish_log.py": (
        _radish_args,
        [rf"^ism +energy +{NUMBER} +held-out within one cell {NUMBER}",
         rf"^bp-max +energy +{NUMBER} +held-out within one cell {NUMBER}",
         r"^forward model vs ISM, held-out beams within one cell: [+-]\d\.\d+$"],
        ["radish_maps/ism.yaml", "radish_maps/bp-max.pgm"]),
    "online_isam2.py": (
        lambda tmp: ["--seconds", "8", "--update-every", "40"],
        [r"^40 scans: re-traced \d+ rays", r"^trajectory: ATE \d\.\d+ m",
         rf"^final map: \d+ x \d+ cells, occupied F1 {NUMBER}"],
        ["online_map.yaml", "online_map.npz"]),
    "compare_solvers.py": (
        lambda tmp: ["--sim-seconds", "5", "--seconds", "1"],
        [rf"^{name} +{NUMBER} +" for name in ("ism", "mh", "mh-heat", "bp-sum", "bp-max", "dd", "srmp")]
        + [rf"^srmp +{NUMBER} +{NUMBER} +{NUMBER}",  # srmp has a bound and a gap
           rf"exact minimum energy {NUMBER} \(gtsam\)",
           r"^every energy at or above the exact minimum, every bound at or below it$"],
        []),
}
SCAN_TO_MAP = (
    lambda tmp: ["--seconds", "20", "--budget", "2", "--resolution", "0.1"],
    [r"^poses: ATE wheel odometry \d\.\d+ m, laser odometry \d\.\d+ m, pose graph \d\.\d+ m",
     rf"^map ism: energy {NUMBER}, occupied F1 {NUMBER}", rf"^map bp-max: energy {NUMBER}, occupied F1 {NUMBER}"],
    ["scan_to_map/trajectory_estimated.txt", "scan_to_map/bp-max.yaml"])


def run_script(path: Path, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(path), *args], check=False, cwd=cwd, capture_output=True, text=True,
                          timeout=TIMEOUT)


def check_run(path: Path, spec, tmp_path: Path) -> None:
    make_args, patterns, outputs = spec
    proc = run_script(path, make_args(tmp_path), tmp_path)
    shown = f"--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr[-4000:]}"
    assert proc.returncode == 0, f"{path.name} exited with {proc.returncode}\n{shown}"
    missing = [p for p in patterns if not re.search(p, proc.stdout, re.MULTILINE)]
    assert not missing, f"{path.name} did not print {missing}\n{shown}"
    for name in outputs:
        assert (tmp_path / name).is_file(), f"{path.name} did not write {name}\n{shown}"


def test_every_example_has_a_run():
    files = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert files, f"no examples in {EXAMPLES}"
    assert sorted(RUNS) == files, "scripts/examples/ and RUNS differ: give each example its arguments and output"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(RUNS))
def test_example_runs_and_prints_what_it_promises(name, tmp_path):
    path = EXAMPLES / name
    assert path.read_text().startswith("#!/usr/bin/env python3\n\"\"\""), f"{name}: a docstring says what it shows"
    check_run(path, RUNS[name], tmp_path)


@pytest.mark.slow
def test_scan_to_map_script(tmp_path):
    check_run(ROOT / "scripts" / "scan_to_map.py", SCAN_TO_MAP, tmp_path)
