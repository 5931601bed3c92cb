"""Strict numerics for every test: floating-point errors raise instead of producing NaN/inf silently."""

import numpy as np
import pytest


@pytest.fixture(autouse=True)
def strict_numerics():
    old = np.seterr(all="raise", under="ignore")
    yield
    np.seterr(**old)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
