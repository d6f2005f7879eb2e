"""Where reference data is looked for: the environment variable, then beside a source checkout only."""

import shutil
import subprocess
import sys
from pathlib import Path

from slam_ogm.io import locate

REPO = Path(__file__).resolve().parents[1]


def test_a_source_checkout_is_found_and_searched():
    assert locate.source_checkout() == REPO
    assert locate.candidate_roots()[-2:] == [REPO / "data", REPO.parent / "shared" / "data"]


def test_an_installed_package_looks_only_where_the_environment_says(monkeypatch, tmp_path):
    monkeypatch.setattr(locate, "source_checkout", lambda: None)
    monkeypatch.delenv(locate.ENV_VAR, raising=False)
    assert locate.candidate_roots() == []
    assert locate.data_root() is None
    assert "installed package" in locate.describe_search()
    (tmp_path / "radish").mkdir()
    monkeypatch.setenv(locate.ENV_VAR, str(tmp_path))
    assert locate.data_root() == tmp_path


def test_a_copied_package_without_pyproject_is_no_checkout(tmp_path):
    """The rule itself, on a package folder copied where no pyproject.toml sits beside it."""
    site = tmp_path / "site-packages"
    shutil.copytree(REPO / "slam_ogm", site / "slam_ogm", ignore=shutil.ignore_patterns("__pycache__"))
    code = "from slam_ogm.io import locate; print(locate.source_checkout())"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"})
    assert out.stdout.strip() == "None", out.stderr
