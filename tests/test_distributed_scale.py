"""`bench --distributed` on a log of the user's (issue 27's scale run): its options reach the section, wrong ones
are one line before any run, and the one-process peak fitted where the whole graph would not fit in memory.

Nothing here maps: the scale run itself takes minutes and gigabytes (slam_ogm/distributed/README.md)."""

from __future__ import annotations

import pytest

from slam_ogm.app.bench import distributed as bench_distributed
from slam_ogm.app.cli import main
from slam_ogm.app.commands import bench as bench_command


def test_the_distributed_options_reach_the_section(monkeypatch, tmp_path, capsys):
    log = tmp_path / "big.log"
    log.write_text("")
    asked = {}

    def fake(**kwargs):
        asked.update(kwargs)
        return {"fake": True}

    monkeypatch.setattr(bench_distributed, "bench_distributed", fake)
    monkeypatch.setattr(bench_distributed, "format_distributed", lambda section: [])
    assert main(["bench", "--distributed", "--distributed-log", str(log), "--distributed-workers", "4,2,4",
                 "--distributed-sweeps", "3", "--distributed-resolution", "0.1", "--distributed-one-process", "fit",
                 "--json", str(tmp_path / "bench.json")]) == 0
    assert asked == {"quick": False, "log": log, "workers": (4, 2), "sweeps": 3, "resolution": 0.1,
                     "one_process": "fit"}
    asked.clear()
    assert main(["bench", "--distributed", "--quick", "--json", str(tmp_path / "bench.json")]) == 0
    assert asked == {"quick": True}  # the section's own defaults


@pytest.mark.parametrize("args, says", [
    (["--distributed-sweeps", "3"], "--distributed-sweeps applies to --distributed"),
    (["--large", "--distributed-log", "x.log"], "--distributed-log applies to --distributed"),
    (["--distributed", "--distributed-log", "nowhere.log"], "--distributed-log nowhere.log: no such file"),
])
def test_wrong_distributed_options_are_one_line_before_any_run(args, says, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for module, section in ((bench_distributed, "bench_distributed"), (bench_command, "bench_large"),
                            (bench_command, "run_bench")):  # none runs: each would take minutes
        monkeypatch.setattr(module, section, lambda *a, _name=section, **kw: pytest.fail(f"{_name} ran"))
    assert main(["bench", *args, "--json", str(tmp_path / "bench.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and err.count("\n") == 0
    assert not (tmp_path / "bench.json").exists()


@pytest.mark.parametrize("workers", ["0,2", ",", "two"])
def test_a_wrong_worker_list_is_refused_by_the_parser(workers, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["bench", "--distributed", "--distributed-workers", workers])
    assert stop.value.code == 2 and "--distributed-workers must be a comma-separated list" in capsys.readouterr().err


def test_the_help_gives_the_sections_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default {','.join(map(str, bench_distributed.WORKERS))})" in text
    assert f"convergence off (default {bench_distributed.SWEEPS})" in text
    shares = ", ".join(f"1/{round(1 / s)}" for s in bench_distributed.FIT_SHARES[:-1])
    assert f"first {shares} and 1/{round(1 / bench_distributed.FIT_SHARES[-1])} of the scans" in text
    assert "{" + ",".join(bench_distributed.ONE_PROCESS) + "}" in text


def test_the_fitted_peak_is_the_line_through_the_smaller_graphs_tables_apart():
    def point(edges, rays, tables):  # 300 MB + 15 bytes an edge, and the tables where a graph has them
        return {"edges": edges, "rays": rays, "tables": tables,
                "peak_rss_mb": 300 + 15 * edges / 2**20 + (4 * (edges + rays) / 2**20 if tables else 0)}

    points = [point(50_000_000, 1_000_000, True), point(100_000_000, 2_000_000, True),
              point(200_000_000, 4_000_000, False)]
    fit = bench_distributed.fitted_peak(points, 800_000_000, 16_000_000, tables=False)
    assert fit["peak_rss_mb"] == pytest.approx(point(800_000_000, 16_000_000, False)["peak_rss_mb"])
    assert fit["intercept_mb"] == pytest.approx(300) and fit["worst_residual_mb"] < 1e-6
    with_tables = bench_distributed.fitted_peak(points, 300_000_000, 6_000_000, tables=True)
    assert with_tables["peak_rss_mb"] == pytest.approx(point(300_000_000, 6_000_000, True)["peak_rss_mb"])
    with pytest.raises(ValueError, match="two graphs of different sizes"):
        bench_distributed.fitted_peak(points[:1], 800_000_000, 16_000_000, tables=False)
