"""The running figures of the nodes (flexmpc_ros.ros.statistics) equal numpy's definitions."""
from __future__ import annotations

import math

import numpy as np
import pytest

from flexmpc_ros.ros.statistics import Samples


@pytest.mark.parametrize("n_added", [1, 2, 3, 7, 100, 999, 1000, 2500])
def test_samples_stats_equal_numpys_median_percentile_and_max(n_added):
    s = Samples(1000)
    values = np.random.default_rng(n_added).lognormal(size=n_added)
    for v in values:
        s.add(float(v))
    window = values[-1000:]
    got = s.stats(scale=1e6)
    assert got["median"] == pytest.approx(np.median(window) * 1e6, rel=1e-12)
    assert got["p99"] == pytest.approx(np.percentile(window, 99.0) * 1e6, rel=1e-12)
    assert got["max"] == np.max(window) * 1e6


def test_samples_stats_skip_non_finite_and_are_nan_when_empty():
    s = Samples(10)
    assert all(math.isnan(v) for v in s.stats().values())
    for v in (1.0, math.nan, 3.0, math.inf, 2.0):
        s.add(v)
    assert s.stats() == {"median": 2.0, "p99": pytest.approx(np.percentile([1, 3, 2], 99)),
                         "max": 3.0}
