"""Hostile command lines and files: exit 2, one line, no warning, nothing written."""

import gzip
import os
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from slam_ogm.app.cli import main
from tests.map_sets import python_sigint  # noqa: F401

BEAMS = 90


def flaser(i: int, x="{x}", y="0.0", theta="0.0") -> str:
    ranges = " ".join(f"{2.0 + 0.01 * ((i * 7 + k) % 50):.2f}" for k in range(BEAMS))
    return f"FLASER {BEAMS} {ranges} {x} {y} {theta} {x} {y} {theta} {i * 0.1:.1f} host {i * 0.1:.1f}"


def log_text(n=30, **pose) -> str:
    lines = ["PARAM robot_front_laser_max 8.0", "PARAM robot_frontlaser_offset 0.0"]
    lines += [flaser(i, **pose).replace("{x}", f"{0.05 * i:.2f}") for i in range(n)]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    out = {"log": d / "ok.log", "pos": d / "pos.log", "neg": d / "neg.log", "param": d / "param.log",
           "traj": d / "traj.txt", "grid": d / "grid.yaml"}
    out["log"].write_text(log_text())
    out["pos"].write_text(log_text(x="1e308"))
    out["neg"].write_text(log_text(y="-1e308"))
    out["param"].write_text("PARAM slam_ogm_front_laser_angular_resolution 1e308\n" + log_text())
    out["traj"].write_text("1e160 1e160 0\n" * 30)
    out["grid"].write_text("image: grid.pgm\nresolution: 0.05\norigin: [1e308, 0.0, 0.0]\n")
    return out


CASES = {
    # item 4: huge but finite numbers
    "margin 1e300": (["map", "{log}", "--margin", "1e300"], "--margin must be 0 to 1000 m, got 1e300"),
    "pose 1e308": (["map", "{pos}"], "pose x must be between -1e+07 and 1e+07 m, got 1e+308"),
    "trajectory 1e160": (["map", "{log}", "--poses", "{traj}"], "traj.txt:1: x must be between"),
    # item 5: option errors and RuntimeWarnings
    "resolution 0": (["map", "{log}", "--resolution", "0"], "--resolution must be positive, got 0"),
    "method nonsense": (["map", "{log}", "--method", "nonsense"], "--method must be one of ism, "),
    "seconds 0": (["map", "{log}", "--seconds", "0"], "--seconds must be positive, got 0"),
    "max-range 0": (["map", "{log}", "--max-range", "0"], "--max-range must be positive, got 0"),
    "resolution inf": (["map", "{log}", "--resolution", "inf"], "--resolution must be 0.0001 to 100 m, got inf"),
    "pose -1e308": (["map", "{neg}"], "pose y must be between -1e+07 and 1e+07 m, got -1e+308"),
    "PARAM resolution 1e308": (["map", "{param}"], "param.log:1: PARAM slam_ogm_front_laser_angular_resolution "
                                                   "must be between -6.28319 and 6.28319 rad, got 1e+308"),
    # item 6: accepted silently though surely a mistake
    "resolution 1e300": (["map", "{log}", "--resolution", "1e300"], "--resolution must be 0.0001 to 100 m"),
    "max-range 1e-30": (["map", "{log}", "--max-range", "1e-30"], "--max-range must be 0.01 to 10000 m"),
    "max-range below every reading": (["map", "{log}", "--max-range", "0.5"], "makes every reading a no-return"),
    "gsm sigma inf": (["map", "{log}", "--model", "gsm", "--sigma", "inf"], "--sigma must be 0.0001 to 100 m"),
    "world-size 1e300": (["simulate", "--world-size", "1e300", "1e300"], "--world-size must be 0.1 to 100000 m"),
    # more of the same kind
    "iters 0": (["map", "{log}", "--iters", "0"], "--iters must be positive, got 0"),
    "iters 2.5": (["map", "{log}", "--iters", "2.5"], "--iters must be a whole number, got '2.5'"),
    "seed huge": (["map", "{log}", "--seed", "9" * 30], "--seed must be 0 to 4294967295"),
    "max-cells 0": (["map", "{log}", "--max-cells", "0"], "--max-cells must be positive"),
    "usable-range nan": (["map", "{log}", "--usable-range", "nan"], "--usable-range must be a number, got nan"),
    "gap -1": (["map", "{log}", "--gap", "-1"], "--gap must be 0 to 1, got -1"),
    "step 0": (["map", "{log}", "--method", "dd", "--step", "0"], "--step must be in (0, 1e+09], got 0"),
    "step text": (["map", "{log}", "--method", "dd", "--step", "abc"], "--step must be a number, got 'abc'"),
    "trace-every 1e3": (["map", "{log}", "--method", "mh", "--trace-every", "1e3"],
                        "--trace-every must be a whole number, got '1e3'"),
    "laser-offset 1e9": (["map", "{log}", "--laser-offset", "1e9"], "--laser-offset must be between -100"),
    "resolution text": (["map", "{log}", "--resolution", "fine"], "--resolution must be a number, got 'fine'"),
    "no value": (["map", "{log}", "--resolution"], "--resolution needs a value"),
    "no out": (["map", "{log}", "--no-out"], "slam-ogm map: error:"),
    "grid origin 1e308": (["map", "{log}", "--grid", "{grid}"], "grid.yaml:3: field 'origin' must be between"),
    "simulate seconds inf": (["simulate", "--seconds", "inf"], "--seconds must be positive, at most 100000 s"),
    "noise -1": (["simulate", "--noise", "-1"], "--noise must be 0 to 100 m, got -1"),
    "run sim-seconds 0": (["run", "--sim-seconds", "0"], "--sim-seconds must be positive"),
    "run model-params pcsm": (["run", "{log}", "--model", "pcsm", "--model-params", "{grid}"],
                              "--model-params holds beam model parameters: it does not apply to --model pcsm"),
    "demo budget 0": (["demo", "--budget", "0"], "--budget must be positive"),
    "bench repeats 0": (["bench", "--repeats", "0"], "--repeats must be positive, got 0"),
    "bench online logs": (["bench", "--online-only", "--online-logs", "cave,paris"],
                          "--online-logs must be a comma-separated list of cave, intel, cave_20min"),
    "bench online logs alone": (["bench", "--online-logs", "cave"],
                                "--online-logs applies to --online-only"),
    "unknown command": (["nonsense"], "slam-ogm: error: command must be one of simulate, map"),
}


def argv_of(case, files, out):
    argv, _ = CASES[case]
    argv = [a.format(**files) for a in argv]
    if argv[0] in ("map", "simulate") and "--no-out" not in argv:
        argv += ["--out", str(out) + (".log" if argv[0] == "simulate" else "")]
    return [a for a in argv if a != "--no-out"]


@pytest.mark.parametrize("case", CASES)
def test_hostile_input_is_one_line_exit_2_without_warnings(case, files, tmp_path, capsys):
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning on the way would become a traceback here
        try:
            code = main(argv_of(case, files, out))
        except SystemExit as e:
            code = e.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1, err
    assert CASES[case][1] in err, err
    assert list(tmp_path.iterdir()) == []


def test_one_bad_pose_among_good_lines_is_skipped_not_fatal(files, tmp_path, capsys):
    text = files["log"].read_text().splitlines()
    text[5] = flaser(3, x="1e308")
    log = tmp_path / "one_bad.log"
    log.write_text("\n".join(text) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code = main(["map", str(log), "--resolution", "0.1", "--out", str(tmp_path / "m")])
    out = capsys.readouterr().out
    assert code == 0 and "skipped 1 malformed lines, first: 6: FLASER: pose x must be between" in out


@pytest.mark.parametrize("case", ["pose 1e308", "resolution 0", "world-size 1e300"])
def test_in_a_real_process_stderr_is_one_line(case, files, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "slam_ogm", *argv_of(case, files, tmp_path / "o")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_sigterm_is_handled_like_ctrl_c(files, tmp_path):
    gz = tmp_path / "big.log.gz"
    gz.write_bytes(gzip.compress(log_text(n=400).encode()))
    proc = subprocess.Popen([sys.executable, "-m", "slam_ogm", "map", str(gz), "--method", "mh", "--seconds", "60",
                             "--resolution", "0.02", "--out", str(tmp_path / "m")], stderr=subprocess.PIPE, text=True)
    time.sleep(8)  # imports, reading, tracing: then the solver runs for a minute
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "slam-ogm map: stopped by SIGTERM; no partial output was left"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.log.gz"]


def test_interrupt_during_the_final_commit_keeps_the_complete_map(files, tmp_path, monkeypatch, capsys, python_sigint):
    """SIGINT held while the map is published, delivered after: exit 0, not 'interrupted'."""
    real = os.replace
    calls = []

    def replace(src, dst):
        calls.append(dst)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    code = main(["map", str(files["log"]), "--resolution", "0.1", "--out", str(tmp_path / "m")])
    captured = capsys.readouterr()
    assert code == 0 and "interrupted" not in captured.err and "written whole" in captured.err
    assert np.load(tmp_path / "m.npz")["labels"].size > 0
