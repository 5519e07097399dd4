"""The simulator as a Gymnasium environment, for peers such as Stable-Baselines3.

``gymnasium.make('tmaml/UnprotectedLeftTurn-v0')`` (registered when this module is
imported) gives :class:`LeftTurnEnv`: one scenario at a time of
:class:`~intersection_sim.env.IntersectionEnv`, the observation one frame of
:mod:`tmaml_planner.features` (``FRAME_SIZE`` features in [-1, 1]), the action the ego's
acceleration in m/s^2 (``Box([-6], [3])``), the simulator's reward, ``terminated`` on a pass
or a collision and ``truncated`` at the time limit. :class:`KFrameState` stacks the last
``k`` frames as the planner does (:class:`~tmaml_planner.features.FrameBuffer`, stable
slots optional), so a peer sees exactly the states our models see.

Which scenario an episode runs: ``reset(options={'scenario_seed': n})`` runs scenario ``n``
(a bank's seed); otherwise ``scenario_seeds(i)`` for the ``i``-th episode since the
environment was made, when given (``training_seed(seed, i)``: our trainer's training
scenarios); otherwise a seed drawn from the environment's ``np_random`` (seeded by
``reset(seed=...)`` as Gymnasium specifies).

Gymnasium is a dependency of the experiment runner (``requirements/experiments.txt``), not
of the nodes: nothing else in the planner imports this module.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.state import Outcome
from tmaml_planner.features import FRAME_SIZE, FrameBuffer, make_frame_ids

ENV_ID = 'tmaml/UnprotectedLeftTurn-v0'
"""The registered id."""

_MAX_SEED = 2**31 - 1


class LeftTurnEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """One frame per observation; see the module docstring."""

    metadata: dict[str, Any] = {'render_modes': []}

    def __init__(self, config: SimConfig | None = None,
                 scenario_seeds: Callable[[int], int] | None = None) -> None:
        """Create the environment on the simulator settings ``config``."""
        super().__init__()
        self.sim = IntersectionEnv(config)
        self.scenario_seeds = scenario_seeds
        self.episodes = 0
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(FRAME_SIZE,), dtype=np.float32)
        self.action_space = spaces.Box(np.float32(ACTION_MIN), np.float32(ACTION_MAX),
                                       shape=(1,), dtype=np.float32)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start the next episode; ``info`` has ``scenario_seed`` and ``slot_ids``."""
        super().reset(seed=seed)
        options = options or {}
        if 'scenario_seed' in options:
            scenario = int(options['scenario_seed'])
        elif self.scenario_seeds is not None:
            scenario = int(self.scenario_seeds(self.episodes))
        else:
            scenario = int(self.np_random.integers(0, _MAX_SEED))
        snap, _ = self.sim.reset(seed=scenario, options={'episode_id': self.episodes})
        self.episodes += 1
        frame, ids = make_frame_ids(snap)
        return frame, {'scenario_seed': scenario, 'slot_ids': ids}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Drive one decision period with ``action[0]`` m/s^2 (clipped to the range)."""
        a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        snap, reward, terminated, truncated, info = self.sim.step(a)
        frame, ids = make_frame_ids(snap)
        out: dict[str, Any] = {'slot_ids': ids, 'outcome': int(info['outcome'])}
        if 'metrics' in info:
            out['metrics'] = info['metrics']
            out['passed'] = info['outcome'] == Outcome.PASSED
        return frame, float(reward), bool(terminated), bool(truncated), out


class KFrameState(gymnasium.ObservationWrapper[np.ndarray, np.ndarray, np.ndarray],
                  gymnasium.utils.RecordConstructorArgs):
    """The last ``k`` frames stacked as the planner stacks them (``k * FRAME_SIZE``)."""

    def __init__(self, env: gymnasium.Env[np.ndarray, np.ndarray], k: int,
                 stable_slots: bool = False) -> None:
        """Wrap ``env`` (a :class:`LeftTurnEnv`, possibly wrapped)."""
        gymnasium.utils.RecordConstructorArgs.__init__(self, k=k, stable_slots=stable_slots)
        gymnasium.ObservationWrapper.__init__(self, env)
        self.buffer = FrameBuffer(k, stable_slots)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(k * FRAME_SIZE,),
                                            dtype=np.float32)
        self._ids: np.ndarray | None = None
        self._episode = 0

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start afresh: the first frame repeated ``k`` times."""
        frame, info = self.env.reset(seed=seed, options=options)
        self._episode += 1
        self._ids = info['slot_ids']
        return self.observation(frame), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step; the state is the last ``k`` frames."""
        frame, reward, terminated, truncated, info = self.env.step(action)
        self._ids = info['slot_ids']
        return self.observation(frame), float(reward), terminated, truncated, info

    def observation(self, observation: np.ndarray) -> np.ndarray:
        """Push the frame and return the stacked state."""
        return self.buffer.push(observation, self._episode, self._ids)


def make_env(k: int = 1, stable_slots: bool = False, config: SimConfig | None = None,
             scenario_seeds: Callable[[int], int] | None = None) -> gymnasium.Env[Any, Any]:
    """``gymnasium.make(ENV_ID)`` with the k-frame state of our models."""
    env = gymnasium.make(ENV_ID, config=config, scenario_seeds=scenario_seeds)
    return KFrameState(env, k, stable_slots)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point='tmaml_planner.gym_env:LeftTurnEnv',
                       max_episode_steps=None)
