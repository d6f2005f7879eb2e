"""`slam-ogm warmup`: a small log mapped in a child process with each method asked for."""

from __future__ import annotations

import pytest

from slam_ogm.app.cli import main


def test_warmup_maps_with_each_method_and_says_where_the_cache_is(capsys):
    assert main(["warmup", "--methods", "ism"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ism: a first map's kernels compiled or loaded in ")
    assert "numba's cache: " in out


def test_warmup_of_an_unknown_method_is_one_line(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["warmup", "--methods", "ism,nope"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("slam-ogm warmup: error: --methods must be a comma-separated list of ism,")


def test_a_warmup_map_that_fails_is_one_line(monkeypatch, capsys):
    from slam_ogm.app import warmup

    monkeypatch.setattr(warmup, "WARMUP_LOG", {**warmup.WARMUP_LOG, "seconds": 0.2})  # a short log: its map fails
    monkeypatch.setattr(warmup.subprocess, "run", lambda *a, **k: type("Done", (), {"returncode": 2,
                                                                                   "stderr": "map: error: bad\n"})())
    assert main(["warmup", "--methods", "ism"]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1].split("\r")[-1]  # after the progress bar
    assert last == "slam-ogm warmup: error: warm-up map with ism failed (2): map: error: bad"
