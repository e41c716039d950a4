"""Shared test set-up: a non-interactive matplotlib backend and the repository root."""

from pathlib import Path

import pytest

try:  # Agg whatever MPLBACKEND says: tests write plots and GIFs, never open windows.
    import matplotlib
except ImportError:  # pragma: no cover - matplotlib is a dependency, but stay importable
    pass
else:
    matplotlib.use("Agg")

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (the folder holding ``lightning_jobs/``, ``ci/``, ``results/``)."""
    return REPO_ROOT
