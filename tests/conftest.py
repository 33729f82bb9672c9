"""Shared test fixtures: paths to the recorded datasets (skipped with a message when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATASETS = (REPO.parent / "shared" / "datasets").resolve()


@pytest.fixture(scope="session")
def datasets_dir() -> Path:
    """``../shared/datasets`` beside the repository, or skip."""
    if not DATASETS.is_dir():
        pytest.skip(
            f"recorded datasets not found at {DATASETS}; place ../shared/datasets beside the repo"
        )
    return DATASETS
