"""`slam-ogm map --resume PREFIX` and `slam-ogm run --resume DIR`: a log split in two, its first half mapped and its
second resumed, gives the map of the whole log; a cut session is one line naming the file; a resume never writes
over its source."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from slam_ogm.app.cli import main
from slam_ogm.io.carmen.writer import write_carmen
from slam_ogm.io.recorded import read_recording
from slam_ogm.maps.files import load_map_npz
from tests.tools.test_cli import run


@pytest.fixture(scope="module")
def halves(tmp_path_factory):
    """(whole log, first half, second half) of a simulated cave run, as CARMEN logs."""
    folder = tmp_path_factory.mktemp("halves")
    whole = folder / "whole.log"
    assert main(["simulate", "--world", "cave", "--seconds", "16", "--seed", "4", "--out", str(whole)]) == 0
    scans = read_recording(whole).scans
    half = scans.n_scans // 2
    write_carmen(folder / "a.log", scans.subset(slice(0, half)))
    write_carmen(folder / "b.log", scans.subset(slice(half, None)))
    return whole, folder / "a.log", folder / "b.log"


def digest(folder, stem):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob(f"{stem}*")) if p.is_file() and ".lock" not in p.name}


def same_labels(a, b) -> float:
    la, lb = load_map_npz(a)["labels"], load_map_npz(b)["labels"]
    assert la.shape == lb.shape
    return float(np.mean(la == lb))


MAP = ["--resolution", "0.2", "--hold-out", "5"]


@pytest.fixture(scope="module")
def mapped(halves, tmp_path_factory):
    whole, a, _ = halves
    out = tmp_path_factory.mktemp("mapped")
    assert main(["map", str(whole), *MAP, "--out", str(out / "whole")]) == 0
    assert main(["map", str(a), *MAP, "--out", str(out / "first")]) == 0
    return out


def test_map_resume_gives_the_map_of_the_whole_log_and_leaves_its_source_alone(halves, mapped, capsys):
    """The whole-log map here is `slam-ogm map` of the whole log with the same options: the resume maps the saved
    scans and the new ones as one log (the model fitted to all of them, the hold-out over all of them)."""
    _, _, b = halves
    before = digest(mapped, "first")
    code, out, err = run(["map", str(b), "--resume", str(mapped / "first"), "--out", str(mapped / "resumed")], capsys)
    assert code == 0, err
    assert "resuming" in out
    assert same_labels(mapped / "whole.npz", mapped / "resumed.npz") >= 0.9999
    assert load_map_npz(mapped / "whole.npz")["energy"] == load_map_npz(mapped / "resumed.npz")["energy"]
    assert digest(mapped, "first") == before  # the source is read, never written
    # the resumed map's own session holds every scan: it can be resumed in turn
    assert (mapped / "resumed.session" / "scans.npz").is_file()


def test_map_resume_refuses_to_write_over_its_source_or_to_read_a_cut_session(halves, mapped, capsys, tmp_path):
    import shutil

    _, _, b = halves
    before = digest(mapped, "first")
    code, _, err = run(["map", str(b), "--resume", str(mapped / "first"), "--out", str(mapped / "first")], capsys)
    assert code == 2 and "would write over the session" in err and len(err.strip().splitlines()) == 1
    assert digest(mapped, "first") == before
    for name in ("session.json", "scans.npz"):
        for cut in ("delete", "truncate"):
            shutil.rmtree(tmp_path / "copy", ignore_errors=True)
            (tmp_path / "copy").mkdir()
            for p in mapped.glob("first*"):
                (shutil.copytree if p.is_dir() else shutil.copy2)(p, tmp_path / "copy" / p.name)
            target = tmp_path / "copy" / "first.session" / name
            if cut == "delete":
                target.unlink()
            else:
                target.write_bytes(target.read_bytes()[:100])
            code, _, err = run(["map", str(b), "--resume", str(tmp_path / "copy" / "first"), "--out",
                                str(tmp_path / "new")], capsys)
            assert code == 2 and str(target) in err and len(err.strip().splitlines()) == 1, err
            assert "Traceback" not in err and not list(tmp_path.glob("new*"))
    # the map beside the session from another save: refused, naming its NPZ
    shutil.copy2(mapped / "whole.npz", tmp_path / "copy" / "first.npz")
    shutil.rmtree(tmp_path / "copy" / "first.session")
    shutil.copytree(mapped / "first.session", tmp_path / "copy" / "first.session")
    code, _, err = run(["map", str(b), "--resume", str(tmp_path / "copy" / "first"), "--out", str(tmp_path / "new")],
                       capsys)
    assert code == 2 and "another save" in err and "first.session" in err
    code, _, err = run(["map", str(b), "--resume", str(mapped / "first"), "--poses", "estimate", "--out",
                        str(tmp_path / "new")], capsys)
    assert code == 2 and "--poses estimate" in err


@pytest.mark.slow
@pytest.mark.parametrize("online", [False, True])
def test_run_resume_gives_the_run_of_the_whole_log(halves, tmp_path, capsys, online):
    """The whole-log run here is `slam-ogm run` (offline or --online) of the whole log with the same options: the
    resume runs the saved scans and the new ones as one log (poses estimated over both, the model fitted anew)."""
    whole, a, b = halves
    opts = ["--resolution", "0.2", "--budget", "5"] + (["--online", "--update-every", "5"] if online else [])
    assert main(["run", str(whole), *opts, "--out", str(tmp_path / "whole")]) == 0
    assert main(["run", str(a), *opts, "--out", str(tmp_path / "first")]) == 0
    before = digest(tmp_path, "first")
    code, out, err = run(["run", str(b), *opts[4:], "--resume", str(tmp_path / "first"), "--out",
                          str(tmp_path / "resumed")], capsys)
    assert code == 0, err
    assert "resuming" in out
    for name in ("bp-max_estimated.npz", "ism_estimated.npz"):
        assert same_labels(tmp_path / "whole" / name, tmp_path / "resumed" / name) >= 0.9999
    assert np.allclose(np.loadtxt(tmp_path / "whole" / "trajectory_estimated.txt"),
                       np.loadtxt(tmp_path / "resumed" / "trajectory_estimated.txt"))
    assert digest(tmp_path, "first") == before
    code, _, err = run(["run", str(b), *opts[4:], "--resume", str(tmp_path / "first"), "--out",
                        str(tmp_path / "first")], capsys)
    assert code == 2 and "would write over the session" in err
    code, _, err = run(["run", str(b), *(["--online"] if not online else []), "--resume", str(tmp_path / "first"),
                        "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and f"resume it {'with' if online else 'without'} --online" in err
    if online:  # the online mapper's own session beside its last map
        from slam_ogm.mapping.online import OnlineMapper

        mapper = OnlineMapper.load(tmp_path / "resumed" / "bp-max_estimated")
        assert np.array_equal(mapper.map().labels, load_map_npz(tmp_path / "resumed" / "bp-max_estimated.npz")[
            "labels"].reshape(-1))
