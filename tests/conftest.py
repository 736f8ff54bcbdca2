"""Shared fixtures: the path to ../shared/data, skipped (or failed when SLAMSCALE_REQUIRE_SHARED=1) if absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data; skips the test when absent, or fails it when SLAMSCALE_REQUIRE_SHARED=1."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        message = f"shared data not found: {path}"
        if os.environ.get("SLAMSCALE_REQUIRE_SHARED") == "1":
            pytest.fail(message + " (SLAMSCALE_REQUIRE_SHARED=1)")
        pytest.skip(message)
    return path


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def tiny_session(tmp_path_factory):
    """A 1 s simulated session (31 frames, one AF lock at frame 28, ground truth), rendered once per test run.
    Tests that modify it copy it first."""
    from slamscale.session_sim import simulate_session

    path = tmp_path_factory.mktemp("tiny") / "session"
    simulate_session(path, trajectory="orbit", duration_s=1.0, seed=0)
    return path


@pytest.fixture(scope="session")
def dask_client():
    """A local Dask cluster of 2 worker processes for the whole session (started on first use, ~2 s)."""
    import logging

    import distributed  # noqa: F401 - configures its logger on import; quietened below

    from slamscale.batch import ClusterConfig
    from slamscale.batch.engine import dask_client as open_client

    logging.getLogger("distributed").setLevel(logging.ERROR)
    with open_client(ClusterConfig(workers=2, memory_limit=None)) as client:
        yield client
