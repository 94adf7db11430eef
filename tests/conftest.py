"""Shared fixtures: the real data sets of docs/data.md, found in ``$M3VSNET_DATA`` (default ``../shared/data``
beside the repository); the tests that need them skip cleanly when they are absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The data sets' folder (docs/data.md): $M3VSNET_DATA, else ../shared/data beside the repository.
DATA = Path(os.environ.get("M3VSNET_DATA") or REPO.parent / "shared" / "data")


def shared_path(*parts: str) -> Path:
    """A path under the data sets' folder (:data:`DATA`), or skip the test when it is not there."""
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (a data set of docs/data.md; set M3VSNET_DATA to its folder)")
    return path


@pytest.fixture
def dtu_scan37_640() -> Path:
    return shared_path("dtu", "scan37_640")


@pytest.fixture
def dtu_train_sample() -> Path:
    return shared_path("dtu", "train_sample_2view")
