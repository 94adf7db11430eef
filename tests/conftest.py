"""Shared fixtures: the team's real data in ../shared/data (skipped cleanly when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test when it is not there (a user's clone)."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the team's shared data)")
    return path


@pytest.fixture
def dtu_scan37_640() -> Path:
    return shared_path("dtu", "scan37_640")


@pytest.fixture
def dtu_train_sample() -> Path:
    return shared_path("dtu", "train_sample_2view")
