"""Shared test set-up: Rerun stays quiet and offline, numpy's global state is left alone."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("MPLBACKEND", "Agg")

# The tests that press Ctrl-C on a child (a sweep, a served run) need SIGINT deliverable. A
# background job of a non-interactive shell (`(python -m pytest &)`) starts with it ignored,
# and an ignored signal stays ignored in every child (exec resets handlers, not SIG_IGN), so
# the children would never see it; a handler here gives them the default disposition.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def _global_defaults_unchanged():
    """Code under test must not touch numpy's global RNG or print options (cf. python-control)."""
    state = np.random.get_state()[1].copy()
    options = np.get_printoptions()
    yield
    assert np.array_equal(np.random.get_state()[1], state), "test changed numpy's global RNG"
    assert np.get_printoptions() == options, "test changed numpy's print options"
