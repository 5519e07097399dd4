"""The single-scenario simulator: a one-slot view of the engine, Gymnasium-style API."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from intersection_sim.engine import BatchedIntersectionEnv, SimConfig
from intersection_sim.layout import Layout
from intersection_sim.scenario import Task
from intersection_sim.state import TrafficSnapshot


class IntersectionEnv:
    """Unprotected left turn with random oncoming traffic, one scenario at a time.

    A :class:`~intersection_sim.engine.BatchedIntersectionEnv` of one slot does the work.
    ``reset(seed=...)`` draws a task from one ``numpy.random.Generator`` seeded with
    ``seed``; the same generator then drives the desired-speed fluctuation, so the same
    seed and actions give the same episode bit for bit (and the same as in any slot of a
    larger batch).
    """

    def __init__(self, config: SimConfig | None = None) -> None:
        """Create an environment; call ``reset`` before ``step``."""
        self.config = config or SimConfig()
        self.engine = BatchedIntersectionEnv(1, self.config)
        self._snap: TrafficSnapshot | None = None
        self._done = True

    # -- episode set-up ------------------------------------------------------------------
    def reset(self, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[TrafficSnapshot, dict[str, Any]]:
        """Start an episode.

        Args:
            seed: seeds the episode's generator; ``None`` draws one.
            options: ``task`` (a :class:`Task` to run instead of sampling one),
                ``episode_id`` (int carried in the snapshots).

        Returns:
            the first snapshot and an info dict with ``seed`` and ``task``.
        """
        options = options or {}
        episode_id = options.get('episode_id')
        info = self.engine.reset(0, seed, task=options.get('task'),
                                 episode_id=None if episode_id is None else int(episode_id))
        self._done = False
        self._snap = self.engine.snapshot(0)
        return self._snap, info

    def step(self, action: float) -> tuple[TrafficSnapshot, float, bool, bool, dict[str, Any]]:
        """Advance one decision period with the ego's longitudinal acceleration ``action``.

        Args:
            action: m/s^2; clipped to [-6, 3]. Non-finite values raise ``ValueError``
                (the ROS node rejects them before they get here).

        Returns:
            snapshot, reward, terminated (collision or pass), truncated (timeout), info with
            ``outcome``, ``reward_terms`` and, at the end, ``metrics``.
        """
        if self._done or self._snap is None:
            raise RuntimeError('step() called on a finished episode; call reset() first')
        if not math.isfinite(action):
            raise ValueError(f'action must be a finite acceleration, got {action!r}')
        res = self.engine.step(np.array([float(action)]))
        snap = self._snap = self.engine.snapshot(0)
        outcome = int(res.outcome[0])
        terminated, truncated = bool(res.terminated[0]), bool(res.truncated[0])
        self._done = terminated or truncated
        info: dict[str, Any] = {'outcome': outcome,
                                'reward_terms': {k: float(t[0]) for k, t in res.terms.items()}}
        if self._done:
            info['metrics'] = self.engine.episode_metrics(0)
        return snap, float(res.reward[0]), terminated, truncated, info

    # -- the slot's state ----------------------------------------------------------------
    @property
    def snapshot(self) -> TrafficSnapshot:
        """The current snapshot."""
        if self._snap is None:
            raise RuntimeError('call reset() first')
        return self._snap

    @property
    def done(self) -> bool:
        """Whether the episode has ended."""
        return self._done

    @property
    def seed(self) -> int | None:
        """Seed of the current episode."""
        return self.engine.seeds[0]

    @property
    def task(self) -> Task | None:
        """Task of the current episode."""
        return self.engine.tasks[0]

    @property
    def layout(self) -> Layout:
        """Layout of the current episode."""
        return self.engine.layout(0)

    @property
    def episode_id(self) -> int:
        """Id of the current episode (-1 before the first reset)."""
        return int(self.engine.episode_id[0])

    @property
    def step_count(self) -> int:
        """Decision steps taken in the current episode."""
        return int(self.engine.step_count[0])

    @property
    def metrics(self) -> dict[str, float]:
        """Return so far, smallest time to collision and largest |jerk| of the episode."""
        m = self.engine.episode_metrics(0)
        return {k: m[k] for k in ('return', 'min_ttc', 'max_abs_jerk')}

