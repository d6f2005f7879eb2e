"""Shared fixtures: reference data (tests/data.py) for tests that need it."""

from __future__ import annotations

import pytest

from tests.data import require_data


@pytest.fixture
def reference_data():
    """require_data as a fixture: reference_data("radish", "intel-corrected.log.gz") -> Path."""
    return require_data
