"""The online benchmark's map comparison: which cells the energy sees under a labelling."""

from __future__ import annotations

import numpy as np

from slam_ogm.app.bench.online import f1_where_seen, seen_cells
from slam_ogm.graph.tinygraph import graph_from_rays


def test_seen_cells_stop_at_each_rays_first_occupied_cell():
    graph = graph_from_rays([[0, 1, 2], [3, 1, 4], [5, 6]], 8)
    labels = np.array([0, 1, 1, 0, 1, 0, 0, 1], dtype=np.uint8)
    assert np.flatnonzero(seen_cells(graph, labels)).tolist() == [0, 1, 3, 5, 6]
    # cell 2 lies behind cell 1 on its only ray: the two maps may disagree there at no cost
    other = labels.copy()
    other[2] = 0
    assert f1_where_seen(graph, labels, other) == 1.0
    other[6] = 1
    assert f1_where_seen(graph, labels, other) < 1.0


def test_bench_online_only_replaces_only_the_online_figures(tmp_path, monkeypatch, capsys):
    import json

    from slam_ogm.app.cli import main
    from slam_ogm.app.commands import bench as bench_command

    # the command's own name for it: patching slam_ogm.app.bench.online's would miss it once the command is imported
    monkeypatch.setattr(bench_command, "bench_online", lambda **kwargs: {"cave": {"skipped": "test"}})
    path = tmp_path / "bench.json"
    path.write_text(json.dumps({"tracing": {"rays_per_second_trace": 1.0}, "online": {"old": {"skipped": "old"}}}))
    assert main(["bench", "--online-only", "--json", str(path)]) == 0
    assert json.loads(path.read_text()) == {"tracing": {"rays_per_second_trace": 1.0},
                                            "online": {"cave": {"skipped": "test"}}}
