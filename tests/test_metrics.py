"""Evaluation metrics: Wilson intervals and the summary of episode results."""

import math

import pytest

from intersection_sim.state import Outcome
from tmaml_planner.metrics import binomial_upper_bound, format_table, summarize, wilson_interval


@pytest.mark.parametrize(('k', 'n', 'lo', 'hi'), [
    (92, 100, 0.850, 0.959),      # the paper's T-DDPG pass rate
    (49, 100, 0.394, 0.587),      # the paper's DDPG pass rate
    (5, 10, 0.237, 0.763),
])
def test_wilson_interval_known_values(k, n, lo, hi):
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=5e-4)
    assert got[0] < k / n < got[1]


def test_wilson_interval_edges():
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0
    assert hi == pytest.approx(0.161, abs=5e-4)
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.161, abs=5e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    # a wider interval for a higher confidence
    assert wilson_interval(30, 60, z=2.576)[0] < wilson_interval(30, 60)[0]


RESULTS = [
    {'outcome': Outcome.PASSED, 'duration': 8.0, 'min_ttc': 2.0, 'max_abs_jerk': 1.0,
     'fallback_steps': 2, 'vetoes': 4},
    {'outcome': Outcome.PASSED, 'duration': 10.0, 'min_ttc': None, 'max_abs_jerk': 3.0},
    {'outcome': Outcome.PASSED, 'duration': 12.5, 'min_ttc': math.inf},
    {'outcome': Outcome.COLLISION, 'duration': 4.0, 'min_ttc': 0.0, 'max_abs_jerk': 8.0,
     'fallback_steps': 1},
    {'outcome': Outcome.TIMEOUT, 'duration': 30.0, 'min_ttc': 4.0, 'vetoes': 1},
]


def test_summarize_rates_and_means_on_a_hand_made_list():
    s = summarize(RESULTS, 'demo')
    assert s['policy'] == 'demo' and s['scenarios'] == 5
    assert s['pass_rate'] == pytest.approx(0.6)
    assert s['collision_rate'] == pytest.approx(0.2)
    assert s['timeout_rate'] == pytest.approx(0.2)
    assert s['pass_rate_ci95'] == pytest.approx(list(wilson_interval(3, 5)))
    assert s['collision_rate_ci95'] == pytest.approx(list(wilson_interval(1, 5)))
    assert s['mean_time_to_pass_s'] == pytest.approx((8.0 + 10.0 + 12.5) / 3)  # passes only
    assert s['mean_min_ttc_s'] == pytest.approx((2.0 + 0.0 + 4.0) / 3)         # finite only
    assert s['mean_max_abs_jerk'] == pytest.approx(4.0)
    assert s['fallback_steps'] == 3
    assert s['vetoes_per_episode'] == pytest.approx(5 / 5)        # absent: none
    assert s['vetoed_episode_share'] == pytest.approx(2 / 5)


def test_summarize_without_passes_or_results():
    s = summarize([RESULTS[3]], 'crash')
    assert s['collision_rate'] == 1.0 and s['pass_rate'] == 0.0
    assert s['mean_time_to_pass_s'] is None
    empty = summarize([], 'none')
    assert empty['scenarios'] == 0 and empty['pass_rate'] == 0.0
    assert empty['pass_rate_ci95'] == [0.0, 1.0]


def test_format_table_has_one_row_per_policy():
    table = format_table([summarize(RESULTS, 'demo'), summarize([RESULTS[3]], 'crash')])
    lines = table.splitlines()
    assert len(lines) == 4
    assert lines[2].startswith('demo') and '60.0%' in lines[2] and '10.17 s' in lines[2]
    assert lines[3].startswith('crash') and '100.0%' in lines[3]
    assert lines[0].split()[-1] == 'vetoes/ep'
    assert lines[2].split()[-1] == '1.00' and lines[3].split()[-2:] == ['-', '0.00']


def test_format_table_keeps_columns_apart_at_100_percent():
    crash = summarize([RESULTS[3]] * 30, 'crash')
    line = format_table([crash]).splitlines()[2]
    assert line.split()[:3] == ['crash', '30', '0.0%']
    assert ' 100.0% [ 89,100]' in line and ']100' not in line


def _binomial_cdf(k: int, n: int, p: float) -> float:
    return sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(k + 1))


@pytest.mark.parametrize('k,n', [(0, 10), (0, 1000), (0, 4000), (1, 10), (3, 1000),
                                 (25, 100), (9, 10)])
def test_collision_upper_bound_is_the_exact_one_sided_95_bound(k, n):
    """Clopper-Pearson: P(X <= k | n, upper) = 5 %; with 0 of n about 3 / n."""
    upper = binomial_upper_bound(k, n)
    assert abs(_binomial_cdf(k, n, upper) - 0.05) < 1e-9
    assert upper > k / n
    if k == 0:
        assert upper == pytest.approx(1 - 0.05 ** (1 / n))
        if n >= 1000:
            assert upper == pytest.approx(3 / n, rel=0.01)
    assert binomial_upper_bound(n, n) == 1.0 and binomial_upper_bound(0, 0) == 1.0


def test_summary_counts_a_timeout_at_the_time_limit_in_the_mean_episode_time():
    rows = [{'outcome': Outcome.PASSED, 'duration': 12.0},
            {'outcome': Outcome.TIMEOUT, 'duration': 30.0},
            {'outcome': Outcome.COLLISION, 'duration': 6.0}]
    s = summarize(rows, policy='p')
    assert s['mean_time_to_pass_s'] == 12.0
    assert s['mean_episode_time_s'] == pytest.approx(16.0)
    assert s['collision_rate_upper95'] == pytest.approx(binomial_upper_bound(1, 3))
