"""The bench's cave: which world its figures come from."""

from __future__ import annotations

import logging

import numpy as np

from slam_ogm.app.bench import common


def test_the_bench_cave_says_which_world_it_is(tmp_path, monkeypatch, caplog):
    # The Stage cave is looked for beside the checkout (io/locate.py): a clone elsewhere gets the built-in
    # cave, another map (the 5-minute online cave: 403 key scans against 398). The two must not share a name.
    from PIL import Image

    bitmap = np.full((40, 40), 255, np.uint8)
    bitmap[10:30, 20] = 0
    path = tmp_path / "cave.png"
    Image.fromarray(bitmap).save(path)
    monkeypatch.setattr(common, "stage_world_path", lambda name: path)
    stage = common.cave_world()
    monkeypatch.setattr(common, "stage_world_path", lambda name: None)
    with caplog.at_level(logging.WARNING, logger=common.__name__):
        builtin = common.cave_world()
    assert stage.name == "cave" and stage.shape == (40, 40)
    assert builtin.name != stage.name
    assert "cave.png not found" in caplog.text
