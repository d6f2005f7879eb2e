"""Where reference data lives: one answer for every module, test and benchmark.

The project ships only data it generates itself. Real data (Stage floor plans, the paper's
recordings, Radish logs) is looked for, in this order, in

1. the folder named by the environment variable ``SLAM_OGM_DATA``;
2. ``data/`` at the top of the checkout, when it holds any of the known sub-folders;
3. ``../shared/data`` beside the checkout (the workplace's copy).

2 and 3 only when the package runs from a source checkout (a pyproject.toml beside the package
folder): an installed package has no checkout, and a folder near site-packages is no data root.

Each candidate is expected to mirror ``../shared/data``: ``stage/``, ``paper/``, ``radish/``.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..core.errors import UserError

ENV_VAR = "SLAM_OGM_DATA"
SUBFOLDERS = ("stage", "paper", "radish")


def source_checkout() -> Path | None:
    """The checkout the package runs from (the folder holding pyproject.toml and slam_ogm/), or None."""
    package = Path(__file__).resolve().parents[1]
    top = package.parent
    return top if (top / "pyproject.toml").is_file() else None


def candidate_roots() -> list[Path]:
    """Every place looked in, in order (whether or not it exists)."""
    roots = []
    if os.environ.get(ENV_VAR):
        roots.append(Path(os.environ[ENV_VAR]).expanduser())
    checkout = source_checkout()
    if checkout is not None:
        roots += [checkout / "data", checkout.parent / "shared" / "data"]
    return roots


def data_root() -> Path | None:
    """The first candidate folder that holds reference data, or None when there is none."""
    env = os.environ.get(ENV_VAR)
    if env and not Path(env).expanduser().is_dir():
        raise UserError(f"{ENV_VAR}={env} is not a folder: point it at a copy of the reference data or unset it")
    for root in candidate_roots():
        if root.is_dir() and any((root / sub).is_dir() for sub in SUBFOLDERS):
            return root
    return None


def data_root_or_default() -> Path:
    """The data root, or where the last candidate (../shared/data) would be: for paths in messages."""
    roots = candidate_roots()
    return data_root() or (roots[-1] if roots else Path(f"${ENV_VAR}"))


def find_data(*parts: str) -> Path | None:
    """The file `parts` under the data root (e.g. find_data("radish", "intel-corrected.log.gz")), or None."""
    root = data_root()
    if root is None:
        return None
    path = root.joinpath(*parts)
    return path if path.exists() else None


def describe_search() -> str:
    """Where data was looked for, for messages that say what to fix."""
    checkout = source_checkout()
    if checkout is None:
        return f"looked in ${ENV_VAR} only (an installed package has no checkout to look beside)"
    return f"looked in ${ENV_VAR}, then {checkout / 'data'}, then {checkout.parent / 'shared' / 'data'}"
