"""Shared test set-up: Rerun stays quiet and offline, numpy's global state is left alone."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def _global_defaults_unchanged():
    """Code under test must not touch numpy's global RNG or print options (cf. python-control)."""
    state = np.random.get_state()[1].copy()
    options = np.get_printoptions()
    yield
    assert np.array_equal(np.random.get_state()[1], state), "test changed numpy's global RNG"
    assert np.get_printoptions() == options, "test changed numpy's print options"
