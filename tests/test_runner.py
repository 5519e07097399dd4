"""SimRunner: episode seeds, command checks, fallbacks, restarts and its decisions."""

import math

import pytest

from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.runner import Decision, Ignored, Kind, Mode, SimRunner
from intersection_sim.state import (
    COMFORTABLE_STOP,
    SOURCE_FALLBACK,
    SOURCE_POLICY,
    Command,
    Outcome,
)


def run_to_end(runner: SimRunner, accel: float = 3.0, limit: int = 400):
    for _ in range(limit):
        _, res = runner.advance(accel, policy='rush')
        if res is not None:
            return res
    raise AssertionError('episode did not end')


def test_episode_i_gets_seed_base_plus_i_and_the_run_stops_after_num_episodes():
    runner = SimRunner(SimConfig(), seed=100, num_episodes=3)
    for i in range(3):
        assert not runner.finished
        snap, res = runner.start_episode()
        assert (res.seed, res.episode_id, snap.episode_id, snap.step) == (100 + i, i, i, 0)
        expected, info = IntersectionEnv().reset(seed=100 + i, options={'episode_id': i})
        assert snap == expected
        assert res.num_vehicles == len(info['task'].vehicles)
        end = run_to_end(runner)
        assert end is res and end.policy == 'rush' and end.steps > 0
    assert runner.finished
    with pytest.raises(RuntimeError, match='all episodes are done'):
        runner.start_episode()


def test_commands_for_other_steps_are_ignored_and_unusable_values_refused():
    """Wrong ids are ignored with the reason; NaN, inf or out-of-range values are refused."""
    runner = SimRunner(SimConfig(), seed=5, num_episodes=1, mode=Mode.REALTIME)
    d = runner.on_command(Command(episode_id=0, step=0, acceleration=0.0))
    assert d.kind is Kind.IGNORE and d.reason == 'no episode running'
    runner.start_episode()
    runner.advance(0.0)
    assert runner.snapshot.step == 1
    for ok in (1.0, -6.0, 3.0):
        fresh = SimRunner(SimConfig(), seed=5, num_episodes=1, mode=Mode.REALTIME)
        fresh.start_episode()
        fresh.advance(0.0)
        assert fresh.on_command(Command(0, 1, ok)).kind is Kind.HOLD
    for (episode, step), needle in (((0, 0), 'step 0'), ((0, 2), 'step 2'),
                                    ((1, 1), 'episode 1')):
        d = runner.on_command(Command(episode, step, 1.0))
        assert d.kind is Kind.IGNORE and needle in d.reason
    refused = 0
    for bad, needle in ((math.nan, 'non-finite'), (math.inf, 'non-finite'),
                        (-math.inf, 'non-finite'), (3.01, 'outside'), (-6.01, 'outside'),
                        (100.0, 'outside')):
        d = runner.on_command(Command(0, 1, bad))
        refused += 1
        # The first refused command decides step 1 (a comfortable stop); later ones are
        # refused and counted too, and ignored as duplicates of a decided step.
        assert d.kind is (Kind.REJECT if refused == 1 else Kind.IGNORE)
        assert needle in d.rejected
        assert runner.result.rejected_commands == refused
    assert runner.result.duplicate_commands == 0    # each command counted once
    assert runner.on_command(Command(0, 1, 1.0)).ignored is Ignored.DUPLICATE
    assert runner.result.duplicate_commands == 1


def test_advance_none_counts_a_fallback_and_applies_a_comfortable_stop():
    assert COMFORTABLE_STOP == -1.0
    runner = SimRunner(SimConfig(), seed=0, num_episodes=0)
    snap, res = runner.start_episode()
    while snap.ego.speed < 1.0:          # find an episode that starts moving
        snap, res = runner.start_episode()
    reference = IntersectionEnv()
    reference.reset(seed=res.seed, options={'episode_id': res.episode_id})
    for i in range(5):
        v_before = snap.ego.speed
        snap, end = runner.advance(None)
        assert end is None
        assert snap.ego.speed == pytest.approx(v_before - 0.1, abs=1e-12)
        assert snap.ego.acceleration == pytest.approx(-1.0)
        assert snap == reference.step(-1.0)[0]
        assert res.fallback_steps == i + 1
    assert res.policy == ''
    runner.advance(0.5, policy='actor')
    assert res.fallback_steps == 5 and res.policy == 'actor'


def test_restart_episode_reproduces_the_first_snapshot():
    runner = SimRunner(SimConfig(), seed=42, num_episodes=2)
    runner.start_episode()
    run_to_end(runner)                                  # episode 0 done
    first, res = runner.start_episode()                 # episode 1, seed 43
    for _ in range(10):
        runner.advance(None)
    assert runner.snapshot != first
    again, res2 = runner.restart_episode()
    assert again == first
    assert (res2.episode_id, res2.seed) == (1, 43)
    assert res2 is not res and res2.fallback_steps == 0
    assert not runner.finished
    end = run_to_end(runner)
    assert end.episode_id == 1 and runner.finished


# -- decisions (what sim_node publishes), without ROS --------------------------------------
def started(mode: Mode = Mode.LOCKSTEP, **kw) -> tuple[SimRunner, Decision]:
    runner = SimRunner(SimConfig(), seed=7, num_episodes=kw.pop('episodes', 1), mode=mode, **kw)
    d = runner.on_start()
    assert d.kind is Kind.START and d.start is not None
    assert d.start.result.outcome == Outcome.STARTED and d.start.state.step == 0
    runner.published((1, 0), now=0.0)
    return runner, d


def cmd(runner: SimRunner, accel: float = 0.5, fallback: bool = False, **kw) -> Command:
    """Return a command answering the runner's current state."""
    snap = runner.snapshot
    return Command(episode_id=kw.pop('episode_id', snap.episode_id),
                   step=kw.pop('step', snap.step), acceleration=accel,
                   source=SOURCE_FALLBACK if fallback else SOURCE_POLICY,
                   policy=kw.pop('policy', 'actor'), stamp=kw.pop('stamp', (1, 0)), **kw)


def test_lockstep_a_command_for_the_current_step_steps_at_once():
    runner, d = started()
    reference = IntersectionEnv()
    reference.reset(seed=7, options={'episode_id': 0})
    d = runner.on_command(cmd(runner, 0.5))
    assert d.kind is Kind.STEP and not d.rejected and d.ended is None and d.start is None
    assert d.state == reference.step(0.5)[0] == runner.snapshot and d.state.step == 1
    assert runner.result.policy == 'actor' and runner.result.fallback_steps == 0


def test_commands_the_safety_gate_changed_are_counted_as_vetoes():
    runner, _ = started()
    runner.on_command(cmd(runner, 0.5))
    runner.on_command(cmd(runner, -2.0, reason='gate: stop before the zone: vehicle 3'))
    runner.on_command(cmd(runner, -6.0, fallback=True, reason='stale: gate: not a veto'))
    assert runner.result.vetoes == 1 and runner.result.fallback_steps == 1
    assert runner.result.as_dict()['vetoes'] == 1


def test_lockstep_wrong_step_and_duplicate_commands_are_ignored():
    runner, _ = started()
    wrong = runner.on_command(cmd(runner, step=3))
    assert wrong.kind is Kind.IGNORE and 'answers episode 0 step 3' in wrong.reason
    other = runner.on_command(cmd(runner, episode_id=1))
    assert other.kind is Kind.IGNORE and 'current is episode 0 step 0' in other.reason
    first = cmd(runner)
    assert runner.on_command(first).kind is Kind.STEP
    dup = runner.on_command(first)                     # the same answer delivered twice
    assert dup.kind is Kind.IGNORE and dup.state is None and runner.snapshot.step == 1
    assert runner.result.rejected_commands == 0


def test_lockstep_a_refused_command_steps_with_a_comfortable_stop():
    runner, _ = started()
    d = runner.on_command(cmd(runner, math.nan))
    assert d.kind is Kind.STEP and d.rejected == 'step 0: non-finite acceleration nan'
    assert d.state.ego.acceleration == pytest.approx(COMFORTABLE_STOP)
    assert runner.result.rejected_commands == 1 and runner.result.fallback_steps == 1


def test_lockstep_a_fallback_for_a_superseded_copy_is_ignored_the_current_one_steps():
    runner, _ = started()
    runner.published((2, 0), now=1.0)                   # the state was sent again (resend)
    stale = runner.on_command(cmd(runner, -1.0, fallback=True, stamp=(1, 0)))
    assert stale.kind is Kind.IGNORE and 'superseded copy' in stale.reason
    assert runner.snapshot.step == 0
    # A policy command answering the old copy still steps: only stale fallbacks are dropped.
    current = runner.on_command(cmd(runner, -1.0, fallback=True, stamp=(2, 0)))
    assert current.kind is Kind.STEP and runner.result.fallback_steps == 1


def test_lockstep_resend_after_resend_s_without_a_command():
    runner, d = started(resend_s=1.0)
    assert runner.on_resend_check(now=0.5).kind is Kind.WAIT
    again = runner.on_resend_check(now=1.0)
    assert again.kind is Kind.RESEND and again.state == d.start.state


def test_realtime_a_tick_steps_with_the_held_command_or_stops_without_one():
    runner, _ = started(Mode.REALTIME)
    assert runner.on_command(cmd(runner, 2.0)).kind is Kind.HOLD
    assert runner.snapshot.step == 0                    # nothing happens before the tick
    d = runner.on_tick()
    assert d.kind is Kind.STEP and d.missed == 0
    assert d.state.ego.acceleration == pytest.approx(2.0)
    d = runner.on_tick()                                 # no command came for step 1
    assert d.kind is Kind.STEP and d.missed == 1
    assert d.state.ego.acceleration == pytest.approx(COMFORTABLE_STOP)
    assert runner.result.fallback_steps == 1 and runner.missed == 1
    refused = runner.on_command(cmd(runner, 99.0))
    assert refused.kind is Kind.REJECT and 'outside' in refused.rejected
    assert refused.state is None and runner.result.rejected_commands == 1
    late = runner.on_command(cmd(runner, 1.0))           # the refused one decided the step
    assert late.ignored is Ignored.DUPLICATE and runner.result.duplicate_commands == 1
    d = runner.on_tick()                                 # the refused command is not held:
    assert d.kind is Kind.STEP and d.missed == 0         # a comfortable stop, not a miss
    assert d.state.ego.acceleration == pytest.approx(COMFORTABLE_STOP)
    assert runner.result.fallback_steps == 2 and runner.missed == 1


def test_episode_end_publishes_the_end_then_the_next_start_and_finishes_after_the_last():
    runner, _ = started(episodes=2)
    ends = []
    while True:
        d = runner.on_command(cmd(runner, 3.0, policy='rush'))
        assert d.kind is Kind.STEP
        if d.ended is None:
            continue
        ends.append(d)
        if d.finished:
            break
        # The terminal state of episode 0, its result, then episode 1's start.
        assert d.state.episode_id == 0 and d.ended.episode_id == 0
        assert d.ended.outcome in (Outcome.PASSED, Outcome.COLLISION, Outcome.TIMEOUT)
        assert d.ended.steps == d.state.step and d.ended.policy == 'rush'
        assert d.start.result.episode_id == 1 and d.start.result.seed == 8
        assert d.start.state.step == 0 and runner.snapshot == d.start.state
    assert [e.ended.episode_id for e in ends] == [0, 1]
    assert ends[-1].start is None and runner.all_done
    after = runner.on_command(cmd(runner, 0.0))
    assert after.kind is Kind.IGNORE and after.reason == 'all episodes are done'
    assert runner.on_tick().kind is Kind.WAIT
    assert runner.on_resend_check(now=100.0).kind is Kind.WAIT


def test_reset_decision_restarts_the_episode_and_drops_the_held_command():
    runner, d = started(Mode.REALTIME)
    runner.on_command(cmd(runner, 2.0))
    runner.on_tick()
    runner.on_command(cmd(runner, 2.0))
    again = runner.on_reset()
    assert again.kind is Kind.START and again.start.state == d.start.state
    assert runner.on_tick().missed == 1                 # the held command was dropped


def test_realtime_a_second_command_for_a_step_is_ignored_the_first_applied():
    """As in lockstep: a duplicated or replayed command cannot change one already held."""
    runner = SimRunner(SimConfig(), seed=3, num_episodes=1, mode=Mode.REALTIME)
    runner.on_start()
    first = runner.on_command(cmd(runner, 2.0))
    second = runner.on_command(cmd(runner, -5.0))
    assert first.kind is Kind.HOLD
    assert second.kind is Kind.IGNORE and 'second command' in second.reason
    d = runner.on_tick()
    assert d.kind is Kind.STEP and d.state.ego.acceleration == pytest.approx(2.0)
    # The next step takes a command again.
    assert runner.on_command(cmd(runner, 1.0)).kind is Kind.HOLD


def _counts(res) -> tuple[int, int, int, int]:
    return (res.rejected_commands, res.duplicate_commands, res.late_commands,
            res.mismatched_commands)


@pytest.mark.parametrize('mode', [Mode.LOCKSTEP, Mode.REALTIME])
def test_every_ignored_command_is_counted_as_what_it_is(mode):
    """Duplicate, late and mismatched commands each have their counter, in both modes."""
    runner = SimRunner(SimConfig(), seed=3, num_episodes=2, mode=mode)
    runner.on_start()

    def drive(step: int) -> None:
        assert runner.on_command(Command(0, step, 0.5)).kind is (
            Kind.STEP if mode is Mode.LOCKSTEP else Kind.HOLD)
        if mode is Mode.REALTIME:
            assert runner.on_tick().kind is Kind.STEP

    drive(0)
    drive(1)
    res = runner.result
    assert _counts(res) == (0, 0, 0, 0)
    d = runner.on_command(Command(0, 1, 0.5))           # step 1 again, it was driven
    assert (d.kind, d.ignored) == (Kind.IGNORE, Ignored.DUPLICATE)
    d = runner.on_command(Command(0, 7, 0.5))           # a step not reached yet
    assert (d.kind, d.ignored) == (Kind.IGNORE, Ignored.MISMATCHED) and 'step 7' in d.reason
    d = runner.on_command(Command(3, 2, 0.5))           # another episode
    assert d.ignored is Ignored.MISMATCHED and 'episode 3' in d.reason
    assert _counts(res) == (0, 1, 0, 2)
    if mode is Mode.REALTIME:
        assert runner.on_tick().missed == 1             # step 2 driven without a command
        d = runner.on_command(Command(0, 2, 0.5))       # ... then its command came
        assert d.ignored is Ignored.LATE and 'late' in d.reason
        assert _counts(res) == (0, 1, 1, 2)
        assert runner.on_command(Command(0, 3, 0.5)).kind is Kind.HOLD
        d = runner.on_command(Command(0, 3, -2.0))      # a second one for the held step
        assert d.ignored is Ignored.DUPLICATE
        assert runner.on_tick().kind is Kind.STEP
        assert runner.snapshot.ego.acceleration == pytest.approx(0.5)   # the first one
        assert _counts(res) == (0, 2, 1, 2)
    d = runner.on_command(Command(0, runner.snapshot.step, math.nan))   # refused: counted
    assert d.rejected and _counts(res)[0] == 1
    before = _counts(res)
    assert runner.on_command(Command(0, 0, math.nan)).rejected      # refused, for a past step
    assert _counts(res) == (before[0] + 1, *before[1:])             # counted once, as refused


def test_commands_for_an_ended_episode_are_late_in_the_next_one():
    runner = SimRunner(SimConfig(), seed=3, num_episodes=3)
    runner.on_start()
    while True:
        d = runner.on_command(Command(runner.snapshot.episode_id, runner.snapshot.step, 3.0))
        if d.ended is not None:
            break
    last = d.ended.steps - 1
    d = runner.on_command(Command(0, last, 3.0))
    assert d.ignored is Ignored.LATE and 'ended' in d.reason
    assert runner.result.episode_id == 1 and runner.result.late_commands == 1
    assert d.ended is None and runner.snapshot.step == 0


def test_realtime_waits_for_a_planner_then_steps_from_its_first_answer():
    runner = SimRunner(SimConfig(), seed=0, num_episodes=1, mode=Mode.REALTIME,
                       planner_wait_s=5.0, resend_s=0.5)
    assert runner.waiting_for_planner
    assert runner.on_tick().kind is Kind.WAIT                 # no episode, nothing to step
    assert runner.on_planner_check(False, 100.0).kind is Kind.WAIT
    assert runner.on_planner_check(False, 102.0).kind is Kind.WAIT
    d = runner.on_planner_check(True, 102.5)                  # connected: the first state
    assert d.kind is Kind.START and 'a planner is connected after 2.5 s' in d.reason
    assert d.start.result.episode_id == 0 and d.start.state.step == 0
    runner.published((1, 0), 102.5)
    assert runner.on_planner_check(True, 102.7).kind is Kind.WAIT    # no answer yet
    d = runner.on_planner_check(True, 103.0)                  # its answer may have been lost
    assert d.kind is Kind.RESEND and d.state.step == 0
    runner.published((1, 1), 103.0)
    assert runner.on_command(Command(0, 0, 2.0)).kind is Kind.HOLD
    d = runner.on_planner_check(True, 103.1)                  # the first tick of the run
    assert d.kind is Kind.STEP and d.state.step == 1 and 'the planner answered' in d.reason
    assert d.state.ego.acceleration == pytest.approx(2.0)
    assert not runner.waiting_for_planner and runner.result.fallback_steps == 0
    assert runner.on_planner_check(True, 104.0).kind is Kind.WAIT    # only once


def test_realtime_with_a_planner_that_never_answers_runs_after_the_wait():
    runner = SimRunner(SimConfig(), seed=0, num_episodes=1, mode=Mode.REALTIME,
                       planner_wait_s=2.0)
    assert runner.on_planner_check(True, 10.0).kind is Kind.START
    d = runner.on_planner_check(True, 12.0)
    assert d.kind is Kind.STEP and 'no answer to the first state after 2.0 s' in d.reason
    assert d.missed == 1 and runner.result.fallback_steps == 1


def test_realtime_without_a_planner_starts_after_the_wait_and_counts_every_stop():
    runner = SimRunner(SimConfig(), seed=0, num_episodes=1, mode=Mode.REALTIME,
                       planner_wait_s=2.0)
    assert runner.on_planner_check(False, 10.0).kind is Kind.WAIT
    d = runner.on_planner_check(False, 12.0)
    assert d.kind is Kind.START and 'no planner after 2.0 s' in d.reason
    while True:
        d = runner.on_tick()
        if d.ended is not None:
            break
    assert d.ended.fallback_steps == d.ended.steps > 0


def test_with_period_keeps_the_time_limit_and_short_substeps():
    base = SimConfig()
    assert base.with_period(0.1) == base
    fast = base.with_period(0.05)
    assert (fast.limits.dt, fast.limits.max_steps, fast.substeps) == (0.05, 600, 2)
    slow = base.with_period(0.5)
    assert (slow.limits.max_steps, slow.substeps) == (60, 10)
    for bad in (0.001, 2.0):
        with pytest.raises(ValueError, match='decision period'):
            base.with_period(bad)
    env = IntersectionEnv(fast)
    snap, _ = env.reset(seed=1)
    for _ in range(10):
        snap, *_ = env.step(0.0)
    assert snap.sim_time == pytest.approx(0.5)


@pytest.mark.parametrize('mode', [Mode.LOCKSTEP, Mode.REALTIME])
def test_reset_after_the_last_episode_runs_it_again(mode):
    """Found by tests/test_fuzz_core.py: a reset after the last episode ran nothing.

    (sim_node with ``exit_on_finish:=false``: ``~/reset`` announced the restart, then every
    command and tick was ignored as 'all episodes are done'.)
    """
    runner, d = started(mode)
    while not runner.all_done:
        runner.on_command(cmd(runner, 3.0))
        if mode is Mode.REALTIME:
            runner.on_tick()
    first = runner.on_reset()
    assert first.kind is Kind.START and first.start.state == d.start.state
    assert not runner.all_done
    runner.published((5, 0), now=10.0)
    steps = 0
    while True:
        c = runner.on_command(cmd(runner, 3.0, stamp=(5, 0)))
        step = runner.on_tick() if mode is Mode.REALTIME else c
        assert step.kind is Kind.STEP
        steps += 1
        if step.ended is not None:
            break
    assert step.finished and runner.all_done and step.ended.steps == steps
    assert runner.on_command(cmd(runner, 0.0)).reason == 'all episodes are done'


def test_lockstep_a_refused_fallback_for_a_superseded_copy_is_counted_once():
    """Found by tests/test_fuzz_core.py: it counted as rejected and as late."""
    runner, _ = started()
    runner.published((2, 0), now=1.0)                   # the state was sent again
    d = runner.on_command(cmd(runner, math.nan, fallback=True, stamp=(1, 0)))
    assert (d.kind, d.ignored) == (Kind.IGNORE, Ignored.LATE) and 'superseded' in d.reason
    assert d.rejected == 'step 0: non-finite acceleration nan' and runner.snapshot.step == 0
    assert _counts(runner.result) == (1, 0, 0, 0)
    d = runner.on_command(cmd(runner, -1.0, fallback=True, stamp=(1, 0)))   # usable: late
    assert d.ignored is Ignored.LATE and not d.rejected
    assert _counts(runner.result) == (1, 0, 1, 0)
    assert runner.on_command(cmd(runner, -1.0, fallback=True, stamp=(2, 0))).kind is Kind.STEP
