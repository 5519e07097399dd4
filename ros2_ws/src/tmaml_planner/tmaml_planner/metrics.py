"""Evaluation metrics over episode results, with Wilson intervals for rates."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from intersection_sim.state import Outcome


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def binomial_upper_bound(k: int, n: int, confidence: float = 0.95) -> float:
    """Exact (Clopper-Pearson) one-sided upper confidence bound of a binomial rate.

    The largest rate p with P(X <= k | n, p) >= 1 - confidence; with ``k = 0`` it is
    ``1 - (1 - confidence) ** (1 / n)``, about 3 / n at 95 % (the rule of three).
    """
    if n <= 0:
        return 1.0
    if k >= n:
        return 1.0
    alpha = 1.0 - confidence
    if k == 0:
        return 1.0 - alpha ** (1.0 / n)

    def cdf(p: float) -> float:
        # P(X <= k) for X ~ Binomial(n, p), summed in log space.
        logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1)
                + i * math.log(p) + (n - i) * math.log1p(-p) for i in range(k + 1)]
        top = max(logs)
        return math.exp(top) * sum(math.exp(v - top) for v in logs)

    lo, hi = k / n, 1.0
    for _ in range(100):                 # cdf falls with p: bisect cdf(p) = alpha
        mid = 0.5 * (lo + hi)
        if cdf(mid) > alpha:
            lo = mid
        else:
            hi = mid
    return hi


def summarize(results: Iterable[Mapping[str, Any]], policy: str) -> dict[str, Any]:
    """Rates, intervals and means over finished episodes.

    Each result needs ``outcome`` (EpisodeEvent code) and ``duration`` (s); ``min_ttc``
    (s or None), ``max_abs_jerk`` (m/s^3) and ``fallback_steps`` are used when present.
    """
    rs = list(results)
    n = len(rs)
    counts = {k: sum(1 for r in rs if r['outcome'] == k)
              for k in (Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT)}
    passed = [float(r['duration']) for r in rs if r['outcome'] == Outcome.PASSED]
    # Every episode's time; a timeout ends at the time limit, so it counts as the limit.
    durations = [float(r['duration']) for r in rs]
    ttcs = [float(r['min_ttc']) for r in rs if r.get('min_ttc') is not None
            and math.isfinite(float(r['min_ttc']))]
    jerks = [float(r['max_abs_jerk']) for r in rs if 'max_abs_jerk' in r]

    def rate(k: Outcome) -> float:
        return counts[k] / n if n else 0.0

    return {
        'policy': policy,
        'scenarios': n,
        'pass_rate': rate(Outcome.PASSED),
        'collision_rate': rate(Outcome.COLLISION),
        'timeout_rate': rate(Outcome.TIMEOUT),
        'pass_rate_ci95': list(wilson_interval(counts[Outcome.PASSED], n)),
        'collision_rate_ci95': list(wilson_interval(counts[Outcome.COLLISION], n)),
        'timeout_rate_ci95': list(wilson_interval(counts[Outcome.TIMEOUT], n)),
        'collision_rate_upper95': binomial_upper_bound(counts[Outcome.COLLISION], n),
        'mean_time_to_pass_s': sum(passed) / len(passed) if passed else None,
        'mean_episode_time_s': sum(durations) / n if n else None,
        'mean_min_ttc_s': sum(ttcs) / len(ttcs) if ttcs else None,
        'mean_max_abs_jerk': sum(jerks) / len(jerks) if jerks else None,
        'fallback_steps': sum(int(r.get('fallback_steps', 0)) for r in rs),
        # Steps whose command the safety gate changed (0 without a gate, or in results
        # recorded before it).
        'vetoes_per_episode': sum(int(r.get('vetoes', 0)) for r in rs) / n if n else 0.0,
        'vetoed_episode_share': sum(int(r.get('vetoes', 0)) > 0 for r in rs) / n if n else 0.0,
    }


def format_table(rows: list[dict[str, Any]]) -> str:
    """Format :func:`summarize` outputs as a fixed-width table, one row per policy."""
    head = (f'{"policy":<22}{"scenarios":>10}{"pass":>18}{"collision":>18}{"timeout":>18}'
            f'{"time to pass":>14}{"vetoes/ep":>11}')
    lines = [head, '-' * len(head)]

    def pct(row: dict[str, Any], key: str) -> str:
        lo, hi = row[f'{key}_ci95']
        return f'{100 * row[key]:5.1f}% [{100 * lo:3.0f},{100 * hi:3.0f}]'

    for r in rows:
        t = r['mean_time_to_pass_s']
        lines.append(f'{r["policy"]:<22}{r["scenarios"]:>10}{pct(r, "pass_rate"):>18}'
                     f'{pct(r, "collision_rate"):>18}{pct(r, "timeout_rate"):>18}'
                     f'{(f"{t:.2f} s" if t is not None else "-"):>14}'
                     f'{r.get("vetoes_per_episode", 0.0):>11.2f}')
    return '\n'.join(lines)


@dataclass(frozen=True)
class RateStats:
    """Message rate over a window of arrivals (what ``ros2 topic hz`` prints)."""

    rate_hz: float        # 1 / mean interval
    min_s: float          # shortest interval
    max_s: float          # longest interval
    std_s: float          # standard deviation of the intervals
    window: int           # intervals in the window

    def __str__(self) -> str:
        """``10.00 Hz (min 0.098 s, max 0.102 s, std dev 0.0010 s, window 99)``."""
        return (f'{self.rate_hz:.2f} Hz (min {self.min_s:.3f} s, max {self.max_s:.3f} s, '
                f'std dev {self.std_s:.4f} s, window {self.window})')


class RateMeter:
    """Arrival times of the last ``window + 1`` messages and the rate they give."""

    def __init__(self, window: int = 100) -> None:
        """Keep the last ``window`` intervals (at least 1)."""
        if window < 1:
            raise ValueError(f'window must be at least 1, got {window}')
        self.times: deque[float] = deque(maxlen=window + 1)
        self.count = 0

    def add(self, t: float) -> None:
        """Note a message that arrived at monotonic time ``t`` (s)."""
        self.times.append(float(t))
        self.count += 1

    def stats(self) -> RateStats | None:
        """Return the rate over the window (None before two messages, or if no time passed)."""
        t = list(self.times)
        gaps = [b - a for a, b in zip(t, t[1:], strict=False)]
        if not gaps or sum(gaps) <= 0.0:
            return None
        mean = sum(gaps) / len(gaps)
        std = math.sqrt(sum((g - mean) ** 2 for g in gaps) / len(gaps))
        return RateStats(1.0 / mean, min(gaps), max(gaps), std, len(gaps))
