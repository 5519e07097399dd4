"""Bag-replay evaluation without ROS: closed loop on logged traffic, open-loop comparison.

Closed loop (nuPlan's non-reactive closed loop): every recorded episode is run again with
the environmental vehicles exactly as logged, step by step, while the ego starts from its
logged step-0 state and is driven by a policy through a :class:`PlannerCore` (frame buffer,
resets and fallbacks as in the planner node). The ego moves as in the simulator: the
decision period split into ``SimConfig.substeps`` integration steps by the engine's own
:func:`intersection_sim.rules.advance_ego`, the command clipped by
:func:`intersection_sim.reward.clip_action`, its pose from the layout's ego path. Outcomes,
rewards and times to collision are the engine's array rules applied to the composed snapshot
(:func:`intersection_sim.reward.outcome_of`, :func:`~intersection_sim.reward.reward`,
:func:`~intersection_sim.reward.min_ttc`: oriented boxes, goal, time limit); when the
logged traffic runs out before the ego has finished, the outcome is
:attr:`~intersection_sim.state.Outcome.LOG_ENDED`, counted apart.

The logged vehicles do not react to the replayed ego. When the replayed ego drives like the
logged one (the same deterministic policy) the replay reproduces the log exactly, reactions
included; when it drives otherwise, a vehicle that yielded to the logged ego, or followed it
after a merge, would have driven differently in the simulator: :func:`traffic_reacted` flags
such episodes and the summaries count them.

Open loop: :func:`open_loop_plan` lists the recorded states to publish to a planner with
their recorded timing and command; :func:`summarize_open_loop` compares the answers (from
:mod:`tmaml_planner.nodes.open_loop_client`) with the recorded commands.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from intersection_sim.bags import BagContents, read_bag
from intersection_sim.conversions import result_from_msg
from intersection_sim.engine import SimConfig
from intersection_sim.layout import Layout, get_layout
from intersection_sim.reward import clip_action, min_ttc, outcome_of, reward
from intersection_sim.rules import abs_jerk, advance_ego, ego_on_merged_path, shares_ego_exit
from intersection_sim.state import (
    EGO_ID,
    SOURCE_FALLBACK,
    TTC_NONE,
    Command,
    EpisodeResult,
    Outcome,
    TrafficSnapshot,
    VehicleSnap,
    outcome_name,
)
from tmaml_planner.metrics import summarize, wilson_interval
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import Policy
from tmaml_planner.recorded.episodes import BagEpisodes, episodes_from_contents
from tmaml_planner.recorded.transitions import RecordedEpisode
from tmaml_planner.safety_gate import SafetyGate

FOLLOW_RANGE_M = 50.0
"""m, a logged vehicle this close behind the logged ego on a shared path may have followed it."""


class ReplayError(ValueError):
    """Bags that give nothing to replay; the text names the problem and the fix."""


# -- loading -----------------------------------------------------------------------------------
@dataclass
class ReplayData(BagEpisodes):
    """The complete episodes of some bags, with what a replay needs besides the states.

    Attributes (besides those of :class:`tmaml_planner.recorded.episodes.BagEpisodes`; each
    episode's ``log_times`` are the log times of its states):
        logged: per episode, the recorded end-of-episode event or None.
    """

    logged: list[EpisodeResult | None] = field(default_factory=list)


def _final_events(contents: BagContents,
                  episodes: Sequence[RecordedEpisode]) -> list[EpisodeResult | None]:
    """Find the first end-of-episode event of each episode logged after its last state."""
    events = [(m.log_time_ns, m.msg) for m in contents['episode_event']
              if int(m.msg.outcome) != Outcome.STARTED]
    out: list[EpisodeResult | None] = []
    for ep in episodes:
        found = next((e for t, e in events
                      if t >= ep.log_times[-1] and int(e.episode_id) == ep.episode_id), None)
        out.append(result_from_msg(found) if found is not None else None)
    return out


def load_replay(paths: Iterable[str | os.PathLike[str]]) -> ReplayData:
    """Read bags and collect their complete episodes with log times and recorded results.

    A truncated bag is used up to its last complete chunk; its
    :class:`~intersection_sim.bags.BagWarning` is kept in ``warnings``.

    Raises:
        intersection_sim.bags.BagError: a missing, empty or foreign bag.
        ReplayError: no bag given, or no complete episode in the bags.
    """
    data = ReplayData()
    for p in paths:
        contents = read_bag(Path(p))
        part = episodes_from_contents(contents)
        data.extend(part)
        data.logged += _final_events(contents, part.episodes)
    if not data.bags:
        raise ReplayError('no bag given: pass one or more bag directories (or .mcap files)')
    if not data.episodes:
        why = f' ({data.skipped[0]})' if data.skipped else ''
        states = 'no traffic_state messages' if not data.skipped else 'no complete episode'
        raise ReplayError(f'{states} in {", ".join(data.bags)}{why}: nothing to replay; '
                          f'record whole episodes (sim_node with bag_path:=DIR) and retry')
    return data


# -- the ego, as the simulator moves it -----------------------------------------------------
def ego_step(s: float, v: float, action: float,
             config: SimConfig) -> tuple[float, float, float]:
    """Advance the ego one decision period as :meth:`IntersectionEnv.step` does.

    Args:
        s: m, arc length of the ego's box centre on its path.
        v: m/s, speed.
        action: m/s^2, the command; clipped to the action range like the simulator does.
        config: the simulator settings (decision period, sub-steps).

    Returns:
        the new arc length and speed, and the acceleration over the period (m/s^2).
    """
    ss, vs, a = advance_ego(np.array([s]), np.array([v]), clip_action(np.array([float(action)])),
                            config.limits.dt, config.substeps)
    return float(ss[-1][0]), float(vs[-1][0]), float(a[0])


def ego_snapshot(layout: Layout, like: VehicleSnap, s: float, v: float, a: float) -> VehicleSnap:
    """Build the ego at arc length ``s`` of the layout's ego path (size as ``like``)."""
    x, y, yaw = layout.ego_path.pose(s)
    return VehicleSnap(id=EGO_ID, x=float(x), y=float(y), yaw=float(yaw), speed=v,
                       acceleration=a, length=like.length, width=like.width, route=0,
                       lane=0, path_s=s)


def traffic_reacted(ep: RecordedEpisode, follow_range: float = FOLLOW_RANGE_M) -> bool:
    """Whether a logged vehicle may have reacted to the logged ego.

    True when a vehicle was yielding at some step, or was on a path that merges into the
    ego's exit with the ego ahead of it on the shared part, less than ``follow_range`` m.
    """
    for snap in ep.states:
        lay = get_layout(snap.layout)
        ego = snap.ego
        for o in snap.others:
            if o.yielding:
                return True
            zone = lay.conflicts.get((o.lane, o.route))
            if zone is None:
                continue
            merged, ego_on_path = ego_on_merged_path(
                ego.path_s, ego.path_s + 0.5 * ego.length,
                shares_ego_exit(zone.ego_out, lay.ego_path.length), zone.ego_in, zone.other_in)
            if merged and 0.0 < ego_on_path - o.path_s < follow_range:
                return True
    return False


# -- closed loop ---------------------------------------------------------------------------
@dataclass(kw_only=True)
class ClosedLoopResult(EpisodeResult):
    """One replayed episode: an episode result plus the comparison with the log.

    ``outcome`` is :attr:`Outcome.LOG_ENDED` when the logged traffic ended first;
    ``rejected_commands`` stays 0 (no simulator refuses the planner's commands here).
    ``ego_s``, ``ego_v`` and ``ego_a`` are the replayed ego's states, one per step.
    """

    source: str = ''
    logged_outcome: int = Outcome.RUNNING
    logged_steps: int = 0
    traffic_reacted: bool = False
    ego_s: list[float] = field(default_factory=list, repr=False)
    ego_v: list[float] = field(default_factory=list, repr=False)
    ego_a: list[float] = field(default_factory=list, repr=False)

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict without the trajectories, with outcome names."""
        d = super().as_dict()
        del d['rejected_commands']
        d.update(source=self.source, logged_outcome=int(self.logged_outcome),
                 logged_steps=self.logged_steps, traffic_reacted=self.traffic_reacted,
                 logged_outcome_name=outcome_name(self.logged_outcome))
        return d


def replay_episode(ep: RecordedEpisode, core: PlannerCore, config: SimConfig | None = None,
                   seed: int | None = None) -> ClosedLoopResult:
    """Run one recorded episode again with the logged traffic and ``core``'s policy driving.

    Raises:
        ReplayError: an episode with fewer than two states.
    """
    config = config or SimConfig()
    states = ep.states
    if len(states) < 2:
        raise ReplayError(f'episode {ep.episode_id} of {ep.source}: {len(states)} state(s), '
                          f'at least 2 are needed')
    dt = config.limits.dt
    margin = config.ttc_radius_margin
    first = states[0]
    lay = get_layout(first.layout)
    snap = first
    s, v = first.ego.path_s, first.ego.speed
    res = ClosedLoopResult(
        episode_id=ep.episode_id, source=ep.source, seed=seed, layout=first.layout,
        num_vehicles=len(first.others), policy=core.policy.name, outcome=Outcome.RUNNING,
        steps=0, duration=0.0, episode_return=0.0, min_ttc=min_ttc(first, margin),
        max_abs_jerk=0.0, fallback_steps=0, logged_outcome=outcome_of(states[-1], config.limits),
        logged_steps=len(states) - 1, traffic_reacted=traffic_reacted(ep),
        ego_s=[s], ego_v=[v], ego_a=[first.ego.acceleration])
    last = len(states) - 1
    outcome = Outcome.RUNNING
    for t in range(last):
        cmd = core.on_state(snap, 0.0)
        if cmd is None:     # cannot happen: the steps of an episode only go up
            raise ReplayError(f'episode {ep.episode_id}: the planner dropped step {t}')
        res.fallback_steps += cmd.source == SOURCE_FALLBACK
        res.vetoes += cmd.vetoed
        s, v, a = ego_step(s, v, cmd.acceleration, config)
        logged = states[t + 1]
        cur = TrafficSnapshot(step=logged.step, episode_id=logged.episode_id,
                              layout=logged.layout, sim_time=logged.sim_time,
                              ego=ego_snapshot(lay, first.ego, s, v, a), others=logged.others)
        outcome = outcome_of(cur, config.limits)
        res.episode_return += reward(snap, cur, outcome, config.reward)
        res.min_ttc = min(res.min_ttc, min_ttc(cur, margin))
        res.max_abs_jerk = max(res.max_abs_jerk,
                               float(abs_jerk(cur.ego.acceleration, snap.ego.acceleration, dt)))
        res.ego_s.append(s)
        res.ego_v.append(v)
        res.ego_a.append(a)
        snap = cur
        if outcome != Outcome.RUNNING:
            break
    res.steps = snap.step
    res.duration = snap.step * dt
    res.outcome = Outcome.LOG_ENDED if outcome == Outcome.RUNNING else outcome
    return res


def closed_loop(data: ReplayData, policy: Policy, config: SimConfig | None = None,
                gate: SafetyGate | None = None) -> list[ClosedLoopResult]:
    """Replay every episode of ``data`` with ``policy`` (one planner core for all, in order).

    ``gate``: the planner core's safety gate (planner_node runs one by default).
    """
    core = PlannerCore(policy, gate=gate)
    seeds = [None if e is None else e.seed for e in data.logged]
    return [replay_episode(ep, core, config, seed)
            for ep, seed in zip(data.episodes, seeds, strict=True)]


def logged_results(data: ReplayData, config: SimConfig | None = None) -> list[EpisodeResult]:
    """Describe the recorded episodes as results, recomputed from their states by the rules.

    Outcome, return, min TTC and jerk come from the logged states (so a bag without episode
    events is described too); seed, policy, fallback steps and rejected commands, which
    states do not carry, from the recorded event when there is one.
    """
    config = config or SimConfig()
    dt, limits = config.limits.dt, config.limits
    out = []
    for ep, event in zip(data.episodes, data.logged, strict=True):
        states, final = ep.states, ep.states[-1]
        ret, jerk = 0.0, 0.0
        for prev, cur in zip(states, states[1:], strict=False):
            ret += reward(prev, cur, outcome_of(cur, limits), config.reward)
            jerk = max(jerk, float(abs_jerk(cur.ego.acceleration, prev.ego.acceleration, dt)))
        out.append(EpisodeResult(
            episode_id=ep.episode_id, seed=event.seed if event is not None else None,
            outcome=outcome_of(final, limits), layout=final.layout,
            num_vehicles=len(states[0].others),
            policy=event.policy if event is not None else '', steps=final.step,
            duration=final.step * dt, episode_return=ret,
            min_ttc=min(min_ttc(s, config.ttc_radius_margin) for s in states),
            max_abs_jerk=jerk,
            fallback_steps=event.fallback_steps if event is not None else 0,
            rejected_commands=event.rejected_commands if event is not None else 0,
            vetoes=event.vetoes if event is not None else 0))
    return out


def _rate_fields(results: Sequence[dict[str, Any]], outcome: int, key: str) -> dict[str, Any]:
    n = len(results)
    k = sum(1 for r in results if r['outcome'] == outcome)
    return {key: k / n if n else 0.0, f'{key}_ci95': list(wilson_interval(k, n))}


def summarize_closed_loop(results: Sequence[EpisodeResult], policy: str) -> dict[str, Any]:
    """Rates with Wilson intervals (log ended apart), mean time to pass, TTC, agreement."""
    rows = [r.as_dict() for r in results]
    out = summarize(rows, policy)
    out.update(_rate_fields(rows, Outcome.LOG_ENDED, 'log_ended_rate'))
    ttcs = [float(r['min_ttc']) for r in rows if r.get('min_ttc') is not None]
    finite = [t for t in ttcs if math.isfinite(t)]
    out['min_ttc_s'] = min(finite) if finite else (TTC_NONE if ttcs else None)
    if rows and 'logged_outcome' in rows[0]:
        out['same_outcome_as_log'] = sum(r['outcome'] == r['logged_outcome'] for r in rows)
        out['traffic_reacted_episodes'] = sum(bool(r['traffic_reacted']) for r in rows)
    return out


def _pct(row: dict[str, Any], key: str) -> str:
    lo, hi = row[f'{key}_ci95']
    return f'{100 * row[key]:5.1f}% [{100 * lo:3.0f},{100 * hi:3.0f}]'


def format_closed_loop_table(rows: Sequence[dict[str, Any]]) -> str:
    """Format :func:`summarize_closed_loop` outputs, one row per policy."""
    head = (f'{"policy":<24}{"episodes":>9}{"pass":>16}{"collision":>16}{"timeout":>16}'
            f'{"log ended":>16}{"time to pass":>14}{"min TTC":>9}')
    lines = [head, '-' * len(head)]
    for r in rows:
        t, ttc = r['mean_time_to_pass_s'], r.get('min_ttc_s')
        lines.append(f'{r["policy"]:<24}{r["scenarios"]:>9}{_pct(r, "pass_rate"):>16}'
                     f'{_pct(r, "collision_rate"):>16}{_pct(r, "timeout_rate"):>16}'
                     f'{_pct(r, "log_ended_rate"):>16}'
                     f'{(f"{t:.2f} s" if t is not None else "-"):>14}'
                     f'{(f"{ttc:.2f} s" if ttc is not None else "-"):>9}')
    return '\n'.join(lines)


# -- open loop -----------------------------------------------------------------------------
@dataclass(frozen=True)
class OpenLoopRequest:
    """One recorded state to publish to a planner.

    Attributes:
        episode: index of its episode in :attr:`ReplayData.episodes`.
        snap: the recorded state.
        offset_s: s after the first request at the recorded rate (from the log times).
        recorded: the recorded command answering it (m/s^2), or None when the simulator got
            none in time (missing or late).
    """

    episode: int
    snap: TrafficSnapshot
    offset_s: float
    recorded: float | None


@dataclass(frozen=True)
class Answer(Command):
    """A planner's command answering one request, and how long it took.

    Attributes:
        latency_s: s from the request's publication to the command's reception.
    """

    latency_s: float = 0.0

    @classmethod
    def to(cls, command: Command, latency_s: float) -> Answer:
        """Return ``command`` as an answer that took ``latency_s``."""
        return cls(**{f.name: getattr(command, f.name) for f in fields(Command)},
                   latency_s=latency_s)


def open_loop_plan(data: ReplayData) -> list[OpenLoopRequest]:
    """Every state that the planner answered in the recording (terminal states excluded)."""
    plan: list[OpenLoopRequest] = []
    t0 = min((ep.log_times[0] for ep in data.episodes), default=0)
    for i, ep in enumerate(data.episodes):
        times = ep.log_times
        for snap, t in zip(ep.states[:-1], times[:-1], strict=True):
            rec = None if snap.step in ep.late else ep.commands.get(snap.step)
            plan.append(OpenLoopRequest(i, snap, (t - t0) * 1e-9, rec))
    return plan


def summarize_open_loop(plan: Sequence[OpenLoopRequest], answers: Sequence[Answer | None],
                        policy: str) -> dict[str, Any]:
    """Command errors against the recorded commands, fallbacks and answer latencies.

    Errors are over the states with both a recorded command and an answer; latencies over
    the answered states (publication to reception). ``late_at_recorded_rate`` counts the
    answers that took longer than the recorded gap to the next state of their episode (a
    real-time simulator at that rate would have applied its fallback instead).
    """
    if len(plan) != len(answers):
        raise ValueError(f'{len(answers)} answers for {len(plan)} requests')
    got = [a for a in answers if a is not None]
    errs = np.array([a.acceleration - r.recorded for r, a in zip(plan, answers, strict=True)
                     if a is not None and r.recorded is not None], dtype=np.float64)
    lat = np.array([a.latency_s for a in got], dtype=np.float64) * 1e3
    abs_e = np.abs(errs)

    def stat(x: np.ndarray, f: Any) -> float | None:
        return float(f(x)) if x.size else None

    late = 0
    for j, (r, a) in enumerate(zip(plan, answers, strict=True)):
        nxt = plan[j + 1] if j + 1 < len(plan) else None
        if a is not None and nxt is not None and nxt.episode == r.episode:
            late += a.latency_s > nxt.offset_s - r.offset_s
    reasons: dict[str, int] = {}
    for a in got:
        if a.source == SOURCE_FALLBACK:
            key = a.reason.split(':')[0] or 'unknown'
            reasons[key] = reasons.get(key, 0) + 1
    return {
        'policy': policy,
        'episodes': len({r.episode for r in plan}),
        'states': len(plan),
        'answered': len(got),
        'unanswered': len(plan) - len(got),
        'compared': int(errs.size),
        'no_recorded_command': sum(r.recorded is None for r in plan),
        'identical_commands': int(np.count_nonzero(errs == 0.0)),
        'mean_abs_error': stat(abs_e, np.mean),
        'max_abs_error': stat(abs_e, np.max),
        'rmse': stat(errs, lambda x: math.sqrt(float(np.mean(x * x)))),
        'mean_error': stat(errs, np.mean),
        'late_at_recorded_rate': late,
        'fallbacks': sum(a.source == SOURCE_FALLBACK for a in got),
        'fallback_reasons': reasons,
        'latency_ms_p50': stat(lat, lambda x: np.percentile(x, 50)),
        'latency_ms_p99': stat(lat, lambda x: np.percentile(x, 99)),
        'latency_ms_mean': stat(lat, np.mean),
        'latency_ms_max': stat(lat, np.max),
    }


def format_open_loop_table(rows: Sequence[dict[str, Any]]) -> str:
    """Format :func:`summarize_open_loop` outputs, one row per policy."""
    head = (f'{"policy":<24}{"states":>8}{"answered":>10}{"MAE":>10}{"max |err|":>11}'
            f'{"RMSE":>10}{"fallbacks":>11}{"p50 ms":>9}{"p99 ms":>9}')
    lines = [head, '-' * len(head)]

    def num(x: float | None, fmt: str) -> str:
        return '-' if x is None else format(x, fmt)

    for r in rows:
        lines.append(f'{r["policy"]:<24}{r["states"]:>8}{r["answered"]:>10}'
                     f'{num(r["mean_abs_error"], ".4f"):>10}{num(r["max_abs_error"], ".4f"):>11}'
                     f'{num(r["rmse"], ".4f"):>10}{r["fallbacks"]:>11}'
                     f'{num(r["latency_ms_p50"], ".2f"):>9}{num(r["latency_ms_p99"], ".2f"):>9}')
    return '\n'.join(lines)

