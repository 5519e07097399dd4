"""Bag replay without ROS: the closed loop on logged traffic and the open-loop figures.

Episodes are recorded in-process (IntersectionEnv + PlannerCore, as sim_node and planner_node
run them) into the same RecordedEpisode values a bag gives (tests/test_bag_eval.py does the
same through real bags and node processes).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.rules import integrate
from intersection_sim.state import SOURCE_FALLBACK, SOURCE_POLICY, Outcome
from tmaml_planner.planner_core import PlannerCore
from tmaml_planner.policies import make_policy
from tmaml_planner.recorded.replay import (
    Answer,
    ReplayData,
    closed_loop,
    ego_step,
    format_closed_loop_table,
    format_open_loop_table,
    logged_results,
    open_loop_plan,
    replay_episode,
    summarize_closed_loop,
    summarize_open_loop,
    traffic_reacted,
)
from tmaml_planner.recorded.transitions import RecordedEpisode

SEEDS = range(20)
# Seeds whose simulator run with the shipped T-MAML-DDPG has vehicles yielding to or
# following the ego (found with these seeds; the rule-based policy never provokes that).
REACTING = {7, 8, 15, 17}


def record(seed: int, spec: str) -> tuple[RecordedEpisode, dict]:
    """Run one episode of ``spec`` in the simulator; return it as recorded and its metrics."""
    env = IntersectionEnv(SimConfig())
    core = PlannerCore(make_policy(spec, threads=1))
    snap, _ = env.reset(seed=seed, options={'episode_id': seed})
    ep = RecordedEpisode(seed, [snap], source='in-process')
    while True:
        cmd = core.on_state(snap, 0.0)
        assert cmd is not None and cmd.source == SOURCE_POLICY
        ep.commands[snap.step] = cmd.acceleration
        snap, _, term, trunc, info = env.step(cmd.acceleration)
        ep.states.append(snap)
        if term or trunc:
            return ep, info['metrics']


@pytest.fixture(scope='module')
def runs() -> dict[str, list[tuple[RecordedEpisode, dict]]]:
    """Run SEEDS in the simulator under the rule-based policy and T-MAML-DDPG."""
    return {spec: [record(s, spec) for s in SEEDS] for spec in ('rule_based', 't_maml_ddpg')}


def data_of(episodes: list[RecordedEpisode]) -> ReplayData:
    for ep in episodes:
        ep.log_times = [int(1e8) * s.step for s in ep.states]
    return ReplayData(episodes=list(episodes), logged=[None] * len(episodes),
                      bags=['in-process'])


def test_ego_step_is_the_simulators_integration() -> None:
    cfg = SimConfig()
    # Clipped to the action range: +10 is +3 m/s^2; 0.2 s of it from 1 m/s.
    s, v, a = ego_step(5.0, 1.0, 10.0, cfg)
    assert v == pytest.approx(1.3) and s == pytest.approx(5.0 + 0.1 + 0.5 * 3.0 * 0.01)
    assert a == pytest.approx(3.0)
    # Braking stops at zero speed within the period (no reversing): 0.5 m/s at -6 m/s^2
    # (clipped) stops after 1/12 s, 0.5^2 / 12 m on.
    s, v, a = ego_step(0.0, 0.5, -50.0, cfg)
    assert v == 0.0 and s == pytest.approx(1.0 / 48.0) and a == pytest.approx(-5.0)
    # Bit for bit the engine's substeps.
    es, ev = np.array([5.0]), np.array([2.0])
    for _ in range(cfg.substeps):
        es, ev = integrate(es, ev, np.array([1.25]), cfg.limits.dt / cfg.substeps)
    assert ego_step(5.0, 2.0, 1.25, cfg)[:2] == (float(es[0]), float(ev[0]))


@pytest.mark.parametrize('spec', ['rule_based', 't_maml_ddpg'])
def test_the_logged_policy_reproduces_the_log_exactly(runs, spec) -> None:
    """Lockstep replay with the policy that drove the log: the same ego, step for step.

    This holds even where logged vehicles yielded to the ego (T-MAML-DDPG's REACTING seeds):
    the replayed ego is the logged one, so the logged reactions stay consistent.
    """
    core = PlannerCore(make_policy(spec, threads=1))
    for ep, m in runs[spec]:
        r = replay_episode(ep, core)
        assert r.outcome == m['outcome'] == r.logged_outcome
        assert r.steps == m['steps'] == len(ep.states) - 1
        assert r.ego_s == [s.ego.path_s for s in ep.states]
        assert r.ego_v == [s.ego.speed for s in ep.states]
        assert r.ego_a == [s.ego.acceleration for s in ep.states]
        assert r.episode_return == pytest.approx(m['return'], abs=1e-9)
        assert r.min_ttc == m['min_ttc']
        assert r.max_abs_jerk == pytest.approx(m['max_abs_jerk'], abs=1e-9)
        assert r.fallback_steps == 0
    reacted = {ep.episode_id for ep, _ in runs[spec] if traffic_reacted(ep)}
    assert reacted == (REACTING if spec == 't_maml_ddpg' else set())


def test_non_reactive_replay_equals_the_simulator_where_no_vehicle_reacts(runs) -> None:
    """The rule-based log replayed with T-MAML-DDPG against T-MAML-DDPG in the simulator.

    The logged vehicles are replayed as they drove in front of the rule-based ego, which no
    vehicle reacted to. Where no vehicle reacts to the T-MAML-DDPG ego in the simulator
    either, the vehicles drive the same in both runs (their randomness does not depend on
    the ego), so the replay is the simulator's episode exactly, until the log ends. Where
    vehicles yield to or follow that ego in the simulator (REACTING), the replay differs:
    the non-reactive caveat.
    """
    core = PlannerCore(make_policy('t_maml_ddpg', threads=1))
    differ = set()
    for (log, _), (sim, m) in zip(runs['rule_based'], runs['t_maml_ddpg'], strict=True):
        r = replay_episode(log, core)
        n = min(len(log.states), len(sim.states))
        same_traffic = all(log.states[i].others == sim.states[i].others for i in range(n))
        assert same_traffic == (not traffic_reacted(sim)), log.episode_id
        if not same_traffic:
            differ.add(log.episode_id)
            continue
        assert r.ego_s == [s.ego.path_s for s in sim.states[:len(r.ego_s)]]
        if m['steps'] <= r.logged_steps:
            assert (r.outcome, r.steps) == (m['outcome'], m['steps'])
        else:     # the simulator's episode went on past the end of the logged traffic
            assert (r.outcome, r.steps) == (Outcome.LOG_ENDED, r.logged_steps)
    assert differ == REACTING
    # The caveat shows: e.g. a vehicle yielded in the simulator and the ego passed earlier.
    outcomes = {ep.episode_id: (replay_episode(ep, core).steps, m['steps'])
                for (ep, _), (_, m) in zip(runs['rule_based'], runs['t_maml_ddpg'],
                                           strict=True) if ep.episode_id in REACTING}
    assert any(a != b for a, b in outcomes.values())


def test_summary_counts_log_ended_apart_and_formats_a_table(runs) -> None:
    data = data_of([ep for ep, _ in runs['rule_based']])
    results = closed_loop(data, make_policy('t_maml_ddpg', threads=1))
    row = summarize_closed_loop(results, 't_maml_ddpg')
    n = len(results)
    counts = {k: sum(r.outcome == k for r in results)
              for k in (Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT, Outcome.LOG_ENDED)}
    assert sum(counts.values()) == n == row['scenarios']
    assert counts[Outcome.LOG_ENDED] > 0
    assert row['log_ended_rate'] == counts[Outcome.LOG_ENDED] / n
    assert (row['pass_rate'] + row['collision_rate'] + row['timeout_rate']
            + row['log_ended_rate']) == pytest.approx(1.0)
    lo, hi = row['log_ended_rate_ci95']
    assert lo < row['log_ended_rate'] < hi
    assert row['same_outcome_as_log'] == sum(r.outcome == r.logged_outcome for r in results)
    assert row['min_ttc_s'] == min(r.min_ttc for r in results if math.isfinite(r.min_ttc))
    log_row = summarize_closed_loop(logged_results(data), 'log')
    assert log_row['pass_rate'] == sum(m['outcome'] == Outcome.PASSED
                                       for _, m in runs['rule_based']) / n
    assert log_row['log_ended_rate'] == 0.0
    table = format_closed_loop_table([log_row, row])
    assert 'log ended' in table.splitlines()[0]
    assert f'{100 * row["log_ended_rate"]:5.1f}%' in table.splitlines()[3]
    d = results[0].as_dict()
    assert 'ego_s' not in d and d['outcome_name'] in ('passed', 'collision', 'timeout',
                                                      'log_ended')


def test_logged_results_recompute_the_simulators_metrics_from_the_states(runs) -> None:
    """Outcome, return, min TTC and jerk of a log, from its states, are the simulator's own."""
    for spec in ('rule_based', 't_maml_ddpg'):
        data = data_of([ep for ep, _ in runs[spec]])
        for res, (ep, m) in zip(logged_results(data), runs[spec], strict=True):
            assert res.episode_id == ep.episode_id and res.steps == m['steps']
            assert res.outcome == m['outcome'] and res.duration == m['duration']
            assert res.episode_return == m['return']
            assert res.min_ttc == m['min_ttc'] and res.max_abs_jerk == m['max_abs_jerk']
            assert res.seed is None and res.policy == ''          # no recorded event


def test_open_loop_plan_and_figures() -> None:
    ep, _ = record(3, 'rule_based')
    ep.late.add(2)               # a command that came too late: nothing to compare with
    data = data_of([ep])
    plan = open_loop_plan(data)
    assert len(plan) == len(ep.states) - 1            # the terminal state is not answered
    assert [r.snap for r in plan] == ep.states[:-1]
    assert plan[2].recorded is None and plan[3].recorded == ep.commands[3]
    assert plan[5].offset_s == pytest.approx(0.5)
    exact = [Answer(r.snap.episode_id, r.snap.step, ep.commands[r.snap.step], SOURCE_POLICY,
                    latency_s=1e-3 * (1 + i % 3)) for i, r in enumerate(plan)]
    row = summarize_open_loop(plan, exact, 'rule_based')
    assert row['max_abs_error'] == 0.0 and row['rmse'] == 0.0 and row['fallbacks'] == 0
    assert row['compared'] == len(plan) - 1 == row['identical_commands']
    assert row['latency_ms_p50'] == pytest.approx(2.0) and row['late_at_recorded_rate'] == 0
    off = list(exact)
    off[0] = Answer(0, 0, ep.commands[0] + 0.3, SOURCE_POLICY, latency_s=1e-3)
    off[1] = Answer(0, 1, ep.commands[1] - 0.4, SOURCE_FALLBACK, reason='stale: old',
                    latency_s=1e-3)
    off[4] = None
    off[6] = Answer(0, 6, ep.commands[6], SOURCE_POLICY, latency_s=0.25)   # after the next was due
    row = summarize_open_loop(plan, off, 'x')
    m = row['compared']
    assert m == len(plan) - 2 and row['unanswered'] == 1
    assert row['max_abs_error'] == pytest.approx(0.4)
    assert row['mean_abs_error'] == pytest.approx(0.7 / m)
    assert row['rmse'] == pytest.approx(math.sqrt(0.25 / m))
    assert row['fallbacks'] == 1 and row['fallback_reasons'] == {'stale': 1}
    assert row['late_at_recorded_rate'] == 1
    table = format_open_loop_table([row])
    assert 'RMSE' in table and f'{row["rmse"]:.4f}' in table
