"""Map sets a reader can trust: signals at every step of a save, killed and concurrent writers."""

import multiprocessing
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from slam_ogm.app import cli
from slam_ogm.core.errors import UserError
from slam_ogm.io import locks
from slam_ogm.maps import files as mapio
from tests.map_sets import leftovers, python_sigint, race_two_writers, save, set_state, signal_sweep  # noqa: F401


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_signal_at_any_step_of_a_save_leaves_the_old_set_or_the_new_one(tmp_path, signame, python_sigint):
    previous = cli._handle_termination()  # SIGTERM raises Terminated, as in the CLI
    try:
        outcomes = signal_sweep(tmp_path, getattr(signal, signame))
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    assert set(outcomes) == {"a", "b"}, outcomes  # interrupts before the commit, and held during it
    assert sum(outcomes.values()) >= 12  # staging, lock, renames, fsyncs: every step was tried


def test_interrupt_raised_inside_a_rename_rolls_back(tmp_path, monkeypatch):
    """KeyboardInterrupt out of the second os.replace."""
    prefix = tmp_path / "m"
    save(prefix, "a")
    calls = []
    real = os.replace

    def replace(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        save(prefix, "b")
    monkeypatch.undo()
    assert set_state(prefix) == "a" and leftovers(tmp_path) == []
    assert mapio.load_map(f"{prefix}.yaml")[0].shape == (60, 90)


def _killed_mid_commit(prefix: str) -> None:
    real = os.replace
    calls = []

    def replace(src, dst):
        real(src, dst)
        calls.append(dst)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGKILL)

    os.replace = replace
    save(prefix, "b")


def test_a_writer_killed_mid_commit_is_caught_by_readers_and_cleaned_by_the_next_save(tmp_path):
    prefix = tmp_path / "m"
    save(prefix, "a")
    proc = multiprocessing.get_context("fork").Process(target=_killed_mid_commit, args=(str(prefix),))
    proc.start()
    proc.join()
    assert proc.exitcode == -signal.SIGKILL
    assert set_state(prefix).startswith("mixed")
    assert leftovers(tmp_path)  # its backups and temp files
    with pytest.raises(UserError, match=r"m\.yaml: map files from different saves: m\.png .*out of step") as err:
        mapio.load_map(f"{prefix}.yaml")
    assert "\n" not in str(err.value)
    with pytest.raises(UserError, match="different saves"):
        mapio.grid_from_yaml(f"{prefix}.yaml")  # what --grid uses
    save(prefix, "a")
    assert set_state(prefix) == "a" and leftovers(tmp_path) == []


def test_stale_files_of_dead_writers_go_and_live_ones_stay(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    live = str(os.getppid())
    names = [f".m.pgm.{dead}-abc123.tmp", f".m.npz.{dead}-x_9.bak", f".m.yaml.{live}-abc.tmp",
             ".m.pgm.legacy.tmp", f".other.pgm.{dead}-a.tmp"]
    for name in names:
        (tmp_path / name).write_bytes(b"junk")
    save(tmp_path / "m", "a")
    assert leftovers(tmp_path) == sorted(names[2:])


def test_hand_mixed_set_names_the_odd_file(tmp_path):
    save(tmp_path / "m", "a")
    old_npz = (tmp_path / "m.npz").read_bytes()
    save(tmp_path / "m", "a")
    (tmp_path / "m.npz").write_bytes(old_npz)  # same grid, another save: only the ids can tell
    with pytest.raises(UserError, match=r"m\.npz \(generation [0-9a-f]+\) out of step with m\.yaml, m\.pgm, m\.png"):
        mapio.load_map(tmp_path / "m.yaml")
    # A map not written by save_map has no ids and is not checked.
    yaml = (tmp_path / "m.yaml").read_text()
    (tmp_path / "m.yaml").write_text("\n".join(line for line in yaml.splitlines() if "generation" not in line))
    assert mapio.load_map(tmp_path / "m.yaml")[0].shape == (60, 90)


def test_every_file_of_a_save_carries_its_generation(tmp_path):
    paths = save(tmp_path / "m", "a")
    ids = {kind: mapio._file_generation(path) for kind, path in paths.items() if kind != "yaml"}
    ids["yaml"] = mapio.read_map_yaml(paths["yaml"]).generation
    assert len(set(ids.values())) == 1 and len(ids["yaml"]) == 16
    assert str(np.load(paths["npz"])["generation"]) == ids["yaml"]
    assert save(tmp_path / "m", "a") and mapio.read_map_yaml(paths["yaml"]).generation != ids["yaml"]


def test_readers_wait_for_a_writer_holding_the_lock(tmp_path):
    save(tmp_path / "m", "a")
    with locks.locked(mapio.lock_path(tmp_path / "m")):
        code = ("import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDONLY); "
                "fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)")
        proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / ".m.lock")], capture_output=True)
        assert proc.returncode != 0  # a reader's shared lock must wait
    assert subprocess.run([sys.executable, "-c", code, str(tmp_path / ".m.lock")]).returncode == 0


@pytest.mark.parametrize("slow", [0.0, 0.01])
def test_two_concurrent_writers_never_mix_a_set(tmp_path, slow):
    outcomes = race_two_writers(tmp_path, rounds=20, slow=slow)
    assert set(outcomes) <= {"a", "b"}, outcomes
    assert sum(outcomes.values()) == 20
