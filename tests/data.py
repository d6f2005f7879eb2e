"""Reference data for tests: found through slam_ogm.io.locate, the package's one data root.

On a user's machine a missing file skips the test with the reason; in CI (CI=true) it fails,
so a CI without its data cannot pass green.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from slam_ogm.io.locate import describe_search, find_data


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def require_data(*parts: str) -> Path:
    """The reference file `parts` (e.g. "radish", "intel-corrected.log.gz"); skip, or in CI fail, without it."""
    path = find_data(*parts)
    if path is None:
        reason = f"reference data {'/'.join(parts)} not found ({describe_search()})"
        if in_ci():
            pytest.fail(reason + "; CI must have it", pytrace=False)
        pytest.skip(reason)
    return path
