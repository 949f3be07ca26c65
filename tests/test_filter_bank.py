"""The shared filter-bank contract, for every block of the DSC chain that implements it."""

from __future__ import annotations

import numpy as np
import pytest

from mms_twin.control.chd import CHDParams, ContinuousHybridDifferentiator
from mms_twin.control.fof import FirstOrderFilter, FOFParams

T = 1e-3
BANKS = [
    lambda n: ContinuousHybridDifferentiator(CHDParams(), period=T, n_channels=n),
    lambda n: FirstOrderFilter(FOFParams(), period=T, n_channels=n),
]


@pytest.mark.parametrize("make", BANKS, ids=["chd", "fof"])
def test_first_update_starts_each_channel_at_rest_on_its_input(make):
    bank = make(3)
    value, derivative = bank.update([1.0, -2.0, 0.5])
    assert value.tolist() == [1.0, -2.0, 0.5] and derivative.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("make", BANKS, ids=["chd", "fof"])
def test_vector_update_equals_independent_scalar_channels(make):
    t = np.arange(200) * T
    inputs = np.stack([np.sin(3 * t), np.cos(5 * t)], axis=1)
    bank, singles = make(2), [make(1), make(1)]
    for row in inputs:
        value, derivative = bank.update(row)
        for ch, single in enumerate(singles):
            v, d = single.update_channel(0, float(row[ch]))
            assert (value[ch], derivative[ch]) == (v, d)


@pytest.mark.parametrize("make", BANKS, ids=["chd", "fof"])
def test_reset_restarts_identically_and_the_state_moves_between(make):
    bank = make(1)
    first = [bank.update_channel(0, float(np.sin(k * 0.01))) for k in range(100)]
    assert first[-1] != first[0]
    bank.reset()
    again = [bank.update_channel(0, float(np.sin(k * 0.01))) for k in range(100)]
    assert first == again


@pytest.mark.parametrize("make", BANKS, ids=["chd", "fof"])
def test_bad_period_and_channel_count_are_refused(make):
    cls = type(make(1))
    params = CHDParams() if cls is ContinuousHybridDifferentiator else FOFParams()
    with pytest.raises(ValueError, match=rf"{cls.kind} period must be > 0, got 0.0"):
        cls(params, period=0.0)
    with pytest.raises(ValueError, match=rf"{cls.kind} n_channels must be >= 1, got 0"):
        cls(params, period=T, n_channels=0)
