import numpy as np
import pytest

from perception import statistics
from perception.exceptions import InvalidInputError


def test_bootstrap_interval_covers_the_true_rate_about_as_often_as_its_level():
    rng = np.random.default_rng(3)
    covered = [
        lo <= 0.3 <= hi
        for lo, hi in (
            statistics.bootstrap_interval(rng.random(200) < 0.3, seed=s, reps=1000)
            for s in range(200)
        )
    ]
    assert 0.88 <= np.mean(covered) <= 0.99


def test_an_interval_needs_enough_episodes():
    # One episode's difference of +1 resamples to [+1, +1]: an interval that says nothing.
    n = statistics.MIN_INTERVAL_CLUSTERS
    assert statistics.interval_or_none(np.ones(3), np.zeros(3)) is None
    few = np.repeat(np.arange(n - 1), 2)
    assert statistics.interval_or_none(np.ones(len(few)), few) is None
    rng = np.random.default_rng(4)
    values, groups = rng.random(4 * n), np.repeat(np.arange(n), 4)
    assert statistics.interval_or_none(values, groups) == statistics.bootstrap_interval(
        values, groups
    )
    assert statistics.interval_or_none(values) == statistics.bootstrap_interval(values)


def test_bootstrap_interval_resamples_whole_clusters():
    # 10 objects whose queries all succeed or all fail: 500 values, but only 10 independent ones.
    per_object = np.random.default_rng(4).random(10) < 0.5
    values = np.repeat(per_object, 50).astype(float)
    groups = np.repeat(np.arange(10), 50)
    lo, hi = statistics.bootstrap_interval(values, groups)
    lo_iid, hi_iid = statistics.bootstrap_interval(values)
    assert hi - lo > 3 * (hi_iid - lo_iid)
    # equal-size clusters: the same as bootstrapping the 10 cluster means
    assert (lo, hi) == pytest.approx(statistics.bootstrap_interval(per_object.astype(float)))
    assert lo <= values.mean() <= hi
    assert statistics.bootstrap_interval(values, groups) == (lo, hi)  # seeded
    assert statistics.bootstrap_interval(np.ones(7)) == (1.0, 1.0)


@pytest.mark.parametrize(
    ("values", "kwargs", "match"),
    [
        ([], {}, "at least one"),
        ([0.0, np.nan], {}, "NaN"),
        ([0.0, 1.0], {"groups": [0]}, "1 labels for 2"),
        ([0.0, 1.0], {"level": 1.0}, "level"),
        ([0.0, 1.0], {"reps": 0}, "reps"),
    ],
)
def test_bootstrap_interval_refuses_bad_input(values, kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        statistics.bootstrap_interval(np.array(values), **kwargs)


@pytest.mark.parametrize("fraction", [1.5, -0.1, float("nan")])
def test_visibility_bin_refuses_a_fraction_outside_0_1(fraction):
    with pytest.raises(InvalidInputError, match=r"\[0, 1\]"):
        statistics.visibility_bin(fraction)


def test_visibility_bins_cover_0_to_1_with_the_last_closed():
    assert statistics.visibility_bin(None) is None
    assert (
        statistics.visibility_bin(1.0) == "0.9-1.0" and statistics.visibility_bin(0.0) == "0.0-0.3"
    )
    assert statistics.visibility_bin(0.3) == "0.3-0.5"
