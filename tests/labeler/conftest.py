"""A small simulated session shared by the labeler tests (one object, five views)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def sim_session_master(tmp_path_factory) -> Path:
    from collector.runner import collect_sim_session

    out = tmp_path_factory.mktemp("labeler-sim") / "session"
    return collect_sim_session(
        out, objects=["crayola_box", "envelope"], rounds=1, grid="five", seed=3
    )


@pytest.fixture
def sim_session(sim_session_master, tmp_path) -> Path:
    """A private copy (tests may damage it)."""
    dst = tmp_path / "session"
    shutil.copytree(sim_session_master, dst)
    shutil.rmtree(dst / "labels", ignore_errors=True)
    shutil.rmtree(dst / "cache", ignore_errors=True)
    return dst
