"""Run policies on banks of scenarios: the shared loop of training and evaluation.

Episodes run side by side in one :class:`BatchedIntersectionEnv` (each slot identical to
an IntersectionEnv of the same seed), actions computed for all of them in one batch,
each with its own frame buffer of frames from :mod:`tmaml_planner.features`, the same
frames the planner node builds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, overload

import numpy as np

from intersection_sim.engine import BatchedIntersectionEnv, SimConfig
from intersection_sim.reward import ACTION_MAX, ACTION_MIN, EpisodeLimits
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import EpisodeResult, TrafficSnapshot
from intersection_sim.tasks import TrafficTask
from tmaml_planner.features import FRAME_SIZE, FrameBuffer, make_frames_ids

# Seeds of the scenario banks; disjoint ranges, so no test scenario is ever trained on.
DEMO_BANK_SEED = 10_000
FINAL_BANK_100_SEED = 500_000
FINAL_BANK_1000_SEED = 600_000
TEST_BANK_SEED = 700_000
VALIDATION_BANK_SEED = 800_000      # tuning the rule (scripts/tune_rule.py); no test bank
FINAL_BANK_3000_SEED = 900_000      # the fresh 3000-scenario test bank
STRESS_BANK_SEED = 950_000          # stress banks (scripts/gate_eval.py), 10000 apart


def training_seed(run_seed: int, episode: int) -> int:
    """Scenario seed of a training episode: ``1e6 * (run_seed + 1) + episode``."""
    return 1_000_000 * (run_seed + 1) + episode


def task_episodes(pairs: Sequence[tuple[TrafficTask, int]],
                  base: ScenarioConfig | None = None
                  ) -> tuple[list[int], list[ScenarioConfig]]:
    """Seeds and generators of episodes ``(task, j)``, for :func:`run_episodes`' ``scenarios``.

    ``base``: the scenario settings the tasks' generators start from (default
    :class:`~intersection_sim.scenario.ScenarioConfig`).
    """
    return ([t.episode_seed(j) for t, j in pairs],
            [t.scenario_config(base) for t, _ in pairs])


# policy(states (B, D) float32, snapshots) -> accelerations (B,)
BatchPolicy = Callable[[np.ndarray, Sequence[TrafficSnapshot]], np.ndarray]

Transition = tuple[np.ndarray, float, float, np.ndarray, float]
"""(state, action, reward, next state, terminal) of one recorded step or decision."""


def ego_speeds(snaps: Sequence[TrafficSnapshot], n: int) -> np.ndarray:
    """Return the ego speeds (m/s) of the first ``n`` snapshots of a batch."""
    return np.array([snaps[j].ego.speed for j in range(n)])


def accel_up_to(accel: float, speeds: np.ndarray, up_to: float,
                dt: float = EpisodeLimits().dt) -> np.ndarray:
    """Return ``accel`` (m/s^2) at these ego speeds, but never more than reaches ``up_to``.

    ``min(accel, (up_to - v) / dt)`` at ego speed ``v``: within one decision period ``dt``
    (s) the ego reaches the speed and then holds it (braking back to it from above, at most
    at ``ACTION_MIN``).
    """
    return np.minimum(accel, np.maximum((up_to - speeds) / dt, ACTION_MIN))


def constant(accel: float, up_to: float | None = None,
             dt: float = EpisodeLimits().dt) -> BatchPolicy:
    """Return a :data:`BatchPolicy` that proposes ``accel`` (m/s^2) in every state.

    With ``up_to`` (m/s), never more than reaches that speed within one decision period
    ``dt`` (s) (:func:`accel_up_to`): the ego accelerates up to the speed and holds it.
    """

    def act(states: np.ndarray, snaps: Sequence[TrafficSnapshot]) -> np.ndarray:
        if up_to is None:
            return np.full(len(states), accel)
        return accel_up_to(accel, ego_speeds(snaps, len(states)), up_to, dt)
    return act


always_go: BatchPolicy = constant(ACTION_MAX)
"""Propose full acceleration in every state: the rusher."""


class Gate(Protocol):
    """The part of :class:`~tmaml_planner.safety_gate.SafetyGate` that run_episodes uses."""

    def filter(self, snap: TrafficSnapshot, proposal: float) -> Any:
        """Return a decision with ``acceleration`` (the command) and ``vetoed``."""
        ...


class LazySnapshots(Sequence[TrafficSnapshot]):
    """Snapshots of some slots of a batched env, built only when a policy reads them."""

    def __init__(self, env: BatchedIntersectionEnv, slots: Sequence[int]) -> None:
        """Wrap the slots ``slots`` of ``env`` (in that order)."""
        self._env = env
        self._slots = list(slots)
        self._cache: dict[int, TrafficSnapshot] = {}

    def __len__(self) -> int:
        """Return the number of slots."""
        return len(self._slots)

    @property
    def episode_indices(self) -> list[int]:
        """Return, for each snapshot, the index in ``seeds`` of its episode."""
        return list(self._slots)

    @overload
    def __getitem__(self, j: int) -> TrafficSnapshot: ...

    @overload
    def __getitem__(self, j: slice) -> Sequence[TrafficSnapshot]: ...

    def __getitem__(self, j: int | slice) -> TrafficSnapshot | Sequence[TrafficSnapshot]:
        """Return the snapshot of the ``j``-th slot (built on first access)."""
        if isinstance(j, slice):
            return [self[i] for i in range(len(self._slots))[j]]
        if j < 0:
            j += len(self._slots)
        if j not in self._cache:
            self._cache[j] = self._env.snapshot(self._slots[j])
        return self._cache[j]


@dataclass(kw_only=True)
class Episode(EpisodeResult):
    """One finished episode of :func:`run_episodes` and, when recorded, its transitions.

    ``outcome`` is a plain int (an :class:`~intersection_sim.state.Outcome` value): the
    trainers keep outcomes in states that ``torch.load(weights_only=True)`` reads back.
    """

    states: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    actions: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    rewards: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    next_states: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    terminals: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))


def run_episodes(seeds: Sequence[int], policy: BatchPolicy, k: int, *,
                 config: SimConfig | None = None, record: bool = False,
                 reset_hook: Callable[[int], None] | None = None,
                 stable_slots: bool = False,
                 scenarios: Sequence[ScenarioConfig] | None = None,
                 gate: Gate | None = None, hold: int = 1) -> list[Episode]:
    """Run one episode per seed, all side by side, and return them in seed order.

    Args:
        seeds: scenario seeds.
        policy: maps the batch of stacked states of the running episodes to actions.
        k: frames per state.
        config: simulator configuration.
        record: keep the transitions (for training).
        reset_hook: called with the index of each episode when it starts (stateful
            policies reset there).
        stable_slots: stack the frames with the newest frame's slot order
            (:class:`~tmaml_planner.features.FrameBuffer`).
        scenarios: one scenario generator per seed, in place of ``config``'s (the
            episodes of :class:`~intersection_sim.tasks.TrafficTask` s, from
            :func:`task_episodes`); each episode is drawn from its seed as usual.
        gate: every action is the policy's proposal, and the simulator executes the
            gate's command for it, as the planner node does; each episode's ``vetoes``
            counts the commands that differ from the proposal. Recorded transitions keep
            the proposal, so a learner trained on them learns what to propose behind the
            gate (the gate is part of its environment).
        hold: decide every ``hold`` decision periods: the policy is asked at steps 0,
            hold, 2 hold, ... of the episodes (all start together) and its actions are
            held in between (behind the gate, each step's command is the gate's for the
            held proposal). Recorded transitions are then one per decision: its state and
            action, the rewards of its steps summed, the state after its last step, and
            whether that step ended the episode.
    """
    if not seeds:
        return []
    if hold < 1:
        raise ValueError(f'hold must be a whole number of decision periods >= 1, got {hold}')
    if scenarios is not None and len(scenarios) != len(seeds):
        raise ValueError(f'{len(scenarios)} scenarios for {len(seeds)} seeds')
    env = BatchedIntersectionEnv(len(seeds), config)
    bufs = [FrameBuffer(k, stable_slots) for _ in seeds]
    nveh = []
    for i, seed in enumerate(seeds):
        info = env.reset(i, seed=int(seed), episode_id=i,
                         scenario=None if scenarios is None else scenarios[i])
        nveh.append(len(info['task'].vehicles))
        if reset_hook is not None:
            reset_hook(i)
    frames, ids = make_frames_ids(env, range(len(seeds)))
    states = [bufs[i].push(frames[i], i, ids[i]) for i in range(len(seeds))]
    traj: list[list[Transition]] = [[] for _ in seeds]
    out: list[Episode | None] = [None] * len(seeds)
    running = list(range(len(seeds)))
    vetoes = [0] * len(seeds)
    full = np.zeros(env.num_envs)
    step = 0
    while running:
        snaps = LazySnapshots(env, running)
        if step % hold == 0:
            batch = np.stack([states[i] for i in running])
            actions = np.asarray(policy(batch, snaps), dtype=np.float64)
            full = np.zeros(env.num_envs)
            full[running] = actions.reshape(len(running))
        step += 1
        command = full
        if gate is not None:
            command = full.copy()
            for j, i in enumerate(running):
                d = gate.filter(snaps[j], float(full[i]))
                command[i] = d.acceleration
                vetoes[i] += bool(d.vetoed)
        res = env.step(command)
        frames, ids = make_frames_ids(env, running)
        still = []
        for j, i in enumerate(running):
            nxt = bufs[i].push(frames[j], i, ids[j])
            term = bool(res.terminated[i])
            if record:
                traj[i].append((states[i], float(full[i]), float(res.reward[i]), nxt,
                                float(term)))
            states[i] = nxt
            if term or res.truncated[i]:
                full[i] = 0.0       # an ended slot is not driven on (as before a decision)
                out[i] = _episode(int(seeds[i]), env.episode_metrics(i),
                                  held_transitions(traj[i], hold), nveh[i],
                                  env.layout_names[int(env.layout_index[i])], vetoes[i])
            else:
                still.append(i)
        running = still
    return [e for e in out if e is not None]


def held_transitions(steps: Sequence[Transition], hold: int) -> list[Transition]:
    """Merge an episode's recorded steps into one transition per decision of ``hold`` steps.

    Each decision keeps its first step's state and action (held over its steps), the sum
    of its steps' rewards, its last step's next state and terminal flag. The last
    decision of an episode may have fewer steps. ``hold`` 1 returns the steps.
    """
    if hold == 1:
        return list(steps)
    out = []
    for d in range(0, len(steps), hold):
        part = steps[d:d + hold]
        out.append((part[0][0], part[0][1], float(sum(t[2] for t in part)), part[-1][3],
                    part[-1][4]))
    return out


def _episode(seed: int, m: dict, traj: list, nveh: int, layout: str,
             vetoes: int = 0) -> Episode:
    ep = Episode(seed=seed, outcome=int(m['outcome']), steps=int(m['steps']),
                 duration=float(m['duration']), episode_return=float(m['return']),
                 min_ttc=float(m['min_ttc']), max_abs_jerk=float(m['max_abs_jerk']),
                 num_vehicles=nveh, layout=layout, vetoes=vetoes)
    if traj:
        ep.states = np.stack([t[0] for t in traj]).astype(np.float32)
        ep.actions = np.array([t[1] for t in traj], dtype=np.float32)
        ep.rewards = np.array([t[2] for t in traj], dtype=np.float32)
        ep.next_states = np.stack([t[3] for t in traj]).astype(np.float32)
        ep.terminals = np.array([t[4] for t in traj], dtype=np.float32)
    return ep


def state_dim(k: int) -> int:
    """Length of a k-frame state."""
    return k * FRAME_SIZE
