"""Shared by the tests of service/pointcloud/."""

import numpy as np
import pytest


@pytest.fixture
def cloud() -> np.ndarray:
    """A known (200, 3) cloud with negative and non-integer coordinates."""
    return np.random.default_rng(7).uniform(-2.0, 3.0, size=(200, 3))
