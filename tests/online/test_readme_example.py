"""The README's online-mapping example runs as written."""

from __future__ import annotations

import os
import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def readme_example() -> str:
    text = README.read_text()
    section = text[text.index("## Online mapping beside your own iSAM2"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_online_example_runs(tmp_path, capsys):
    code = readme_example()
    assert "isam.update" in code and "mapper.update(isam.calculateEstimate())" in code
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        scope: dict = {}
        exec(compile(code, str(README), "exec"), scope)
    finally:
        os.chdir(cwd)
    written = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))  # .online_map.lock stays
    assert written == [f"online_map.{s}" for s in ("npz", "pgm", "png", "yaml")]
    mapper, report = scope["mapper"], scope["report"]
    assert report.scans == mapper.n_scans and report.warm
    assert report.rays_retraced > 0  # the loop closure moved scans
    assert scope["occupancy"].labels.any()
    assert "re-traced" in capsys.readouterr().out
