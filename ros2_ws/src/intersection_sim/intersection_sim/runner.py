"""Episode bookkeeping of the simulator node, without ROS.

The runner owns the environment, the seed of every episode (``seed + episode index``,
so a run of N episodes is a fixed bank of scenarios), command checking and the
per-episode metrics that go into an EpisodeEvent.
"""

from __future__ import annotations

from intersection_sim.conversions import check_acceleration
from intersection_sim.env import IntersectionEnv, SimConfig
from intersection_sim.state import EpisodeResult, Outcome, TrafficSnapshot

COMFORTABLE_STOP = -1.0   # m/s^2, applied when no usable command is there


class SimRunner:
    """Runs episodes ``0 .. num_episodes - 1`` (``0`` = forever) one step at a time."""

    def __init__(self, config: SimConfig, seed: int, num_episodes: int) -> None:
        """Create the runner; ``start_episode`` begins the first episode."""
        self.env = IntersectionEnv(config)
        self.base_seed = int(seed)
        self.num_episodes = int(num_episodes)
        self.episode_index = -1
        self.result: EpisodeResult | None = None
        self.snapshot: TrafficSnapshot | None = None

    @property
    def finished(self) -> bool:
        """All requested episodes are done."""
        return (self.num_episodes > 0 and self.episode_index >= self.num_episodes - 1
                and self.env.done)

    def seed_of(self, index: int) -> int:
        """Return the seed of episode ``index``."""
        return self.base_seed + index

    def start_episode(self) -> tuple[TrafficSnapshot, EpisodeResult]:
        """Reset the environment for the next episode; return its first state."""
        if self.num_episodes > 0 and self.episode_index >= self.num_episodes - 1:
            raise RuntimeError('all episodes are done')
        self.episode_index += 1
        seed = self.seed_of(self.episode_index)
        snap, info = self.env.reset(seed=seed, options={'episode_id': self.episode_index})
        self.snapshot = snap
        self.result = EpisodeResult(episode_id=self.episode_index, seed=seed,
                                    outcome=Outcome.STARTED,
                                    layout=snap.layout,
                                    num_vehicles=len(info['task'].vehicles), policy='')
        return snap, self.result

    def restart_episode(self) -> tuple[TrafficSnapshot, EpisodeResult]:
        """Run the current episode again from its start (same seed, same id)."""
        self.episode_index = max(self.episode_index - 1, -1)
        return self.start_episode()

    def check_command(self, episode_id: int, step: int, acceleration: float) -> str:
        """``''`` if the command answers the current step and is usable, else why not."""
        snap = self.snapshot
        if snap is None or self.env.done:
            return 'no episode running'
        if episode_id != snap.episode_id or step != snap.step:
            return (f'answers episode {episode_id} step {step}, current is episode '
                    f'{snap.episode_id} step {snap.step}')
        return check_acceleration(acceleration)

    def reject(self) -> None:
        """Count a refused command."""
        if self.result is not None:
            self.result.rejected_commands += 1

    def advance(self, acceleration: float | None,
                policy: str = '') -> tuple[TrafficSnapshot, EpisodeResult | None]:
        """Step with ``acceleration``, or a comfortable stop when it is ``None``.

        Returns:
            the new state, and the finished episode's result when the episode ended.
        """
        res = self.result
        if res is None or self.env.done:
            raise RuntimeError('no episode running; call start_episode()')
        if acceleration is None:
            res.fallback_steps += 1
            acceleration = COMFORTABLE_STOP
        elif policy:
            res.policy = policy
        snap, _, term, trunc, info = self.env.step(acceleration)
        self.snapshot = snap
        if not (term or trunc):
            return snap, None
        m = info['metrics']
        res.outcome = Outcome(info['outcome'])
        res.steps = int(m['steps'])
        res.duration = float(m['duration'])
        res.episode_return = float(m['return'])
        res.min_ttc = float(m['min_ttc'])
        res.max_abs_jerk = float(m['max_abs_jerk'])
        return snap, res
