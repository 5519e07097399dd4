"""ROS integration: sim_node and planner_node as real processes over DDS (DESIGN.md 6, 9).

The test itself plays the missing side as an in-process rclpy node (the probe) where it needs
to inject faults. Every test runs on its own ROS domain and waits with bounded timeouts.
"""

from __future__ import annotations

import math
import time

import pytest

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rclpy.time import Duration  # noqa: E402
from ros_helpers import (  # noqa: E402
    RosTestbed,
    first_state,
    reference_episodes,
    stale_build_note,
)

from intersection_sim.conversions import snapshot_to_msg  # noqa: E402
from tmaml_msgs.msg import (  # noqa: E402
    AccelCommand,
    EpisodeEvent,
    TrafficState,
    VehicleState,
)
from tmaml_planner.cli.launcher import read_results, run_closed_loop  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(60)]

COMFORTABLE_STOP = -1.0   # m/s^2, what both nodes fall back to
DT = 0.1                  # s, decision period of the simulator


def test_parity_in_process_vs_nodes_lockstep(bed: RosTestbed) -> None:
    """Same seeds, rule-based policy: the node pair reproduces the in-process episodes."""
    seed, episodes = 10_000, 5
    expected = reference_episodes(seed, episodes)
    results = run_closed_loop(bed.tmp / 'run', policy='rule_based', episodes=episodes,
                              seed=seed, timeout=25.0, env=bed.env)
    assert len(results) == episodes, bed.logs()
    got = [{k: r[k] for k in ('episode_id', 'seed', 'outcome', 'steps', 'episode_return')}
           for r in results]
    assert got == expected, stale_build_note()
    for r in results:
        assert r['fallback_steps'] == 0 and r['rejected_commands'] == 0, r
        assert r['policy'] == 'rule_based'
    # A bank with more than one outcome, so the comparison is not trivially satisfied.
    assert len({r['outcome'] for r in expected}) > 1


def _command(episode_id: int, step: int, accel: float) -> AccelCommand:
    cmd = AccelCommand()
    cmd.episode_id = episode_id
    cmd.step = step
    cmd.acceleration = accel
    cmd.source = AccelCommand.SOURCE_POLICY
    cmd.policy = 'test_probe'
    return cmd


def test_sim_rejects_bad_commands_and_ignores_wrong_steps(bed: RosTestbed) -> None:
    """NaN, inf, out-of-range: comfortable stop, counted; wrong-step and duplicates ignored."""
    seed = 2
    probe = bed.make_probe()
    driving = {'on': False, 'accel': 2.0}
    pub = probe.publisher('accel_cmd', AccelCommand)

    def drive(msg: TrafficState) -> None:
        if driving['on']:
            pub.publish(_command(msg.episode_id, msg.step, driving['accel']))

    states = probe.subscribe('traffic_state', TrafficState, drive)
    events = probe.subscribe('episode_event', EpisodeEvent)
    sim = bed.start('intersection_sim', 'sim_node',
                    {'mode': 'lockstep', 'seed': seed, 'num_episodes': 1,
                     'lockstep_resend_s': 0.2}, 'sim_node')
    probe.wait_matched(pub, 'traffic_state')

    def max_step() -> int:
        return max((r.msg.step for r in states), default=-1)

    def state_at(step: int) -> TrafficState:
        probe.spin_until(lambda: max_step() >= step, 10.0, f'the state of step {step}')
        assert max_step() == step, f'the simulator ran past step {step}'
        return next(r.msg for r in states if r.msg.step == step)

    s0 = state_at(0)
    assert s0.episode_id == 0
    assert s0.ego.speed > 1.0, 'seed choice: the ego must be moving to see the stop'
    prev = s0
    for step, bad in enumerate([math.nan, math.inf, 50.0]):
        pub.publish(_command(0, step, bad))
        s = state_at(step + 1)
        # The comfortable stop was applied: -1 m/s^2 for one period.
        assert s.ego.acceleration == pytest.approx(COMFORTABLE_STOP, abs=1e-9)
        assert s.ego.speed == pytest.approx(prev.ego.speed + COMFORTABLE_STOP * DT, abs=1e-9)
        prev = s
    assert max_step() == 3

    # Commands that answer another step or episode change nothing.
    for ep, step in [(0, 99), (0, 1), (0, 2), (7, 3)]:
        pub.publish(_command(ep, step, 3.0))
    probe.spin_for(0.6)
    assert max_step() == 3, 'a command for a wrong step or episode advanced the simulator'

    # The same command twice: one step, applied once.
    pub.publish(_command(0, 3, 0.5))
    pub.publish(_command(0, 3, 0.5))
    s4 = state_at(4)
    assert s4.ego.speed == pytest.approx(prev.ego.speed + 0.5 * DT, abs=1e-9)
    probe.spin_for(0.6)
    assert max_step() == 4, 'a duplicate command advanced the simulator twice'
    assert all(r.msg.ego.speed == s4.ego.speed for r in states if r.msg.step == 4)

    # The simulator keeps running: drive the episode to its end with good commands.
    driving['on'] = True
    pub.publish(_command(0, 4, driving['accel']))
    probe.spin_until(lambda: any(r.msg.outcome != EpisodeEvent.OUTCOME_STARTED
                                 for r in events), 20.0, 'the end of the episode')
    end = next(r.msg for r in events if r.msg.outcome != EpisodeEvent.OUTCOME_STARTED)
    assert end.episode_id == 0 and end.seed == seed
    assert end.rejected_commands == 3
    assert end.fallback_steps == 3
    # Each ignored command is counted as what it was: (0, 99) and (7, 3) name no step
    # reached, (0, 1), (0, 2) and the second (0, 3) steps already driven (a resend answered
    # on a loaded machine could add a duplicate).
    assert end.mismatched_commands == 2 and end.late_commands == 0, end
    assert end.duplicate_commands >= 3, end
    log = bed.log_path('sim_node').read_text()
    assert 'ignored a mismatched command: answers episode 0 step 99' in log
    assert 'ignored a duplicate command' in log
    assert end.steps == max_step()       # the terminal state is published too
    assert end.policy == 'test_probe'
    assert sim.wait(10.0) == 0, bed.logs()


def test_episode_events_are_kept_for_a_late_joiner(bed: RosTestbed) -> None:
    """A transient-local subscriber that joins after two episodes still gets their events."""
    results = bed.tmp / 'episodes.jsonl'
    bed.start('tmaml_planner', 'planner_node', {'policy': 'rule_based'}, 'planner_node')
    bed.start('intersection_sim', 'sim_node',
              {'mode': 'lockstep', 'seed': 11, 'num_episodes': 2, 'exit_on_finish': False,
               'results_path': str(results)}, 'sim_node')
    deadline = time.monotonic() + 90.0
    while len(read_results(results) if results.exists() else []) < 2:
        assert time.monotonic() < deadline, f'two episodes did not finish{bed.logs()}'
        time.sleep(0.1)
    probe = bed.make_probe()
    late = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      history=HistoryPolicy.KEEP_LAST,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
    events = probe.subscribe('episode_event', EpisodeEvent, qos=late)
    probe.spin_until(lambda: len(events) >= 4, 15.0, 'the four events of two episodes')
    outcomes = [(e.msg.episode_id, e.msg.outcome) for e in events]
    assert [o[0] for o in outcomes] == [0, 0, 1, 1]
    assert outcomes[0][1] == outcomes[2][1] == EpisodeEvent.OUTCOME_STARTED
    assert {e.msg.seed for e in events} == {11, 12}
    ends = [e.msg for e in events if e.msg.outcome != EpisodeEvent.OUTCOME_STARTED]
    assert [(e.episode_id, e.steps) for e in ends] == \
        [(r['episode_id'], r['steps']) for r in read_results(results)]


def test_a_flood_of_bad_commands_is_counted_but_logged_throttled(bed: RosTestbed) -> None:
    """Hundreds of NaN commands in real time: each refused, the warning at most once a second."""
    probe = bed.make_probe()
    pub = probe.publisher('accel_cmd', AccelCommand)
    sent = {'n': 0}

    def flood(msg: TrafficState) -> None:
        for _ in range(40):
            pub.publish(_command(msg.episode_id, msg.step, math.nan))
            sent['n'] += 1

    probe.subscribe('traffic_state', TrafficState, flood)
    sim = bed.start('intersection_sim', 'sim_node',
                    {'mode': 'realtime', 'rate_hz': 10.0, 'seed': 4, 'num_episodes': 0},
                    'sim_node')
    probe.wait_matched(pub, 'traffic_state')
    probe.spin_until(lambda: sent['n'] >= 400, 30.0, '400 bad commands sent')
    t_flood = 1.0 + sent['n'] / 400       # generous: the flood took about a second
    probe.spin_for(0.5)
    bed.kill(sim)
    log = bed.log_path('sim_node').read_text()
    warned = log.count('rejected command for')
    assert 1 <= warned <= 2 + t_flood, f'{warned} warnings for {sent["n"]} bad commands'


def test_planner_faults_fallback_and_recovery(bed: RosTestbed) -> None:
    """NaN field, truncated bytes, stale stamp: fallbacks; then recovery, duplicates, order."""
    probe = bed.make_probe()
    pub = probe.publisher('traffic_state', TrafficState)
    cmds = probe.subscribe('accel_cmd', AccelCommand)
    bed.start('tmaml_planner', 'planner_node', {'policy': 'rule_based'}, 'planner_node')
    probe.wait_matched(pub, 'accel_cmd')
    snap = first_state(seed=3)

    def state(step: int, age: float = 0.0) -> TrafficState:
        msg = snapshot_to_msg(snap, TrafficState, VehicleState)
        msg.step = step
        msg.header.stamp = (probe.node.get_clock().now() - Duration(seconds=age)).to_msg()
        return msg

    def ask(msg: TrafficState | bytes, timeout: float = 10.0) -> AccelCommand:
        n = len(cmds)
        pub.publish(msg)
        probe.spin_until(lambda: len(cmds) > n, timeout, 'an answer of the planner')
        assert len(cmds) == n + 1, [c.msg for c in cmds[n:]]
        answer = cmds[-1].msg
        if isinstance(msg, TrafficState):
            assert answer.header == msg.header, 'the answer does not echo the header'
        return answer

    # Handshake: the planner's writer may match the probe's reader a little later than the
    # probe sees it; a repeated state is a duplicate and gets the same answer, so repeat.
    first = None
    sent = []
    for _ in range(30):
        sent.append(state(0))
        pub.publish(sent[-1])
        try:
            probe.spin_until(lambda: len(cmds) > 0, 0.5, 'the first answer')
        except AssertionError:
            continue
        first = cmds[0].msg
        break
    assert first is not None, f'no answer to the first state{bed.logs()}'
    probe.spin_for(0.3)   # answers to the repeats, if any, arrive now

    def body(c: AccelCommand) -> tuple:
        return (c.episode_id, c.step, c.acceleration, c.source, c.policy, c.reason)

    # Each repeat is a duplicate: the same command, echoing that repeat's own header (on a
    # loaded machine the answer to one repeat may arrive after the next was sent).
    assert all(body(c.msg) == body(first) for c in cmds), [c.msg for c in cmds]
    assert all(c.msg.header in [m.header for m in sent] for c in cmds)
    assert first.source == AccelCommand.SOURCE_POLICY and not first.reason.startswith(
        ('stale', 'future', 'invalid', 'malformed', 'policy'))      # a gate veto may say why
    assert (first.episode_id, first.step, first.policy) == (0, 0, 'rule_based')

    # A non-finite field: comfortable stop, naming the field.
    bad = state(1)
    bad.ego.speed = math.nan
    c = ask(bad)
    assert (c.episode_id, c.step, c.source) == (0, 1, AccelCommand.SOURCE_FALLBACK)
    assert c.acceleration == COMFORTABLE_STOP
    assert 'ego.speed' in c.reason
    bad = state(2)
    bad.others[0].y = math.inf
    c = ask(bad)
    assert (c.step, c.source, c.acceleration) == (2, AccelCommand.SOURCE_FALLBACK,
                                                  COMFORTABLE_STOP)
    assert 'others[0].y' in c.reason

    # A truncated serialized message: 'malformed' fallback for the step after the last.
    raw = serialize_message(state(3))
    cut = raw[:len(raw) // 2]
    with pytest.raises(Exception):  # noqa: B017 - precondition: the cut really is undecodable
        deserialize_message(cut, TrafficState)
    c = ask(cut)
    assert c.source == AccelCommand.SOURCE_FALLBACK and c.acceleration == COMFORTABLE_STOP
    assert 'malformed' in c.reason
    # Labelled the step after the last usable state (0): bad states do not move it.
    assert (c.episode_id, c.step) == (0, 1)

    # Recovery: the next good state gets a policy command.
    good = state(4)
    c = ask(good)
    assert (c.episode_id, c.step, c.source) == (0, 4, AccelCommand.SOURCE_POLICY)
    assert c.reason == '' or c.reason.startswith('gate: ')
    assert math.isfinite(c.acceleration)

    # A duplicate gets the same command again.
    again = ask(good)
    assert again == c

    # An older step is dropped: the answer that comes next is the one for the newer state.
    n = len(cmds)
    pub.publish(state(2))
    c = ask(state(5))
    assert [x.msg.step for x in cmds[n:]] == [5], 'the older state was answered'
    assert c.source == AccelCommand.SOURCE_POLICY

    # A stale stamp (older than max_state_age_s = 0.5 s): 'stale' fallback.
    c = ask(state(6, age=2.0))
    assert (c.step, c.source, c.acceleration) == (6, AccelCommand.SOURCE_FALLBACK,
                                                  COMFORTABLE_STOP)
    assert c.reason.startswith('stale')
    c = ask(state(7))
    assert (c.step, c.source) == (7, AccelCommand.SOURCE_POLICY)

    # A finite but huge speed (the rule's stopping distance overflowed on it): invalid.
    bad = state(8)
    bad.others[1].speed = 1e154
    c = ask(bad)
    assert (c.step, c.source) == (8, AccelCommand.SOURCE_FALLBACK)
    assert 'others[1].speed' in c.reason and 'plausible' in c.reason
    # A negative stamp (Time.from_msg raised on it): stale, the node lives on.
    neg = state(9)
    neg.header.stamp.sec = -5
    c = ask(neg)
    assert (c.step, c.source) == (9, AccelCommand.SOURCE_FALLBACK)
    assert c.reason.startswith('stale')
    # A stamp an hour ahead of the clock: 'future' fallback (max_state_lead_s = 0.5 s).
    c = ask(state(10, age=-3600.0))
    assert (c.step, c.source) == (10, AccelCommand.SOURCE_FALLBACK)
    assert c.reason.startswith('future')
    # One bad state with a huge step does not make the genuine ones look old.
    huge = state(4294967295, age=2.0)
    c = ask(huge)
    assert c.source == AccelCommand.SOURCE_FALLBACK and c.step == 4294967295
    for step in (11, 12):
        c = ask(state(step))
        assert (c.step, c.source) == (step, AccelCommand.SOURCE_POLICY)

    assert all(math.isfinite(x.msg.acceleration) for x in cmds)


def test_planner_killed_and_restarted_in_realtime(bed: RosTestbed) -> None:
    """Realtime sim: a killed planner means counted comfortable stops; a new one takes over."""
    seed, rate = 14, 20.0
    probe = bed.make_probe()
    states = probe.subscribe('traffic_state', TrafficState)
    cmds = probe.subscribe('accel_cmd', AccelCommand)
    events = probe.subscribe('episode_event', EpisodeEvent)
    planner = bed.start('tmaml_planner', 'planner_node', {'policy': 'rule_based'},
                        'planner_a')
    probe.wait_matched(sub_topic='accel_cmd')
    sim = bed.start('intersection_sim', 'sim_node',
                    {'mode': 'realtime', 'rate_hz': rate, 'seed': seed, 'num_episodes': 1},
                    'sim_node')

    def max_step() -> int:
        return max((r.msg.step for r in states), default=-1)

    def policy_steps() -> list[int]:
        return [r.msg.step for r in cmds if r.msg.source == AccelCommand.SOURCE_POLICY]

    # Both the planner's commands and the simulator's states must be reaching the probe.
    probe.spin_until(lambda: len(policy_steps()) >= 15 and len(states) >= 10, 15.0,
                     'policy commands and states')
    first_policy = min(policy_steps())
    bed.kill(planner)
    last = max(r.msg.step for r in cmds)
    n_before = len(cmds)

    # Planner gone: the simulator keeps stepping on its timer, with comfortable stops.
    gone_from, gone_to = last + 3, last + 25
    probe.spin_until(lambda: max_step() >= gone_to, 10.0, 'states while the planner is gone')
    assert all(r.msg.step <= last + 1 for r in cmds[n_before:]), 'a dead planner answered'
    gone = sorted({r.msg.step: r.msg for r in states
                   if gone_from <= r.msg.step <= gone_to}.items())
    assert [s for s, _ in gone] == list(range(gone_from, gone_to + 1)), (
        f'states were skipped: {[(r.msg.step, round(r.t, 3)) for r in states]} '
        f'{[(r.msg.step, r.msg.source, round(r.t, 3)) for r in cmds]}')
    assert gone[0][1].ego.speed > 0.5, 'seed choice: the ego must be moving to see the stop'
    for (_, a), (_, b) in zip(gone, gone[1:], strict=False):
        assert b.ego.speed <= a.ego.speed + 1e-9, 'the ego sped up with no planner'
    for _, s in gone:
        assert COMFORTABLE_STOP - 1e-9 <= s.ego.acceleration <= 1e-9
        if s.ego.speed > 0.0:
            assert s.ego.acceleration == pytest.approx(COMFORTABLE_STOP, abs=1e-9)

    # A new planner process takes over.
    bed.start('tmaml_planner', 'planner_node', {'policy': 'rule_based'}, 'planner_b')
    probe.spin_until(lambda: sum(s > gone_to for s in policy_steps()) >= 10, 20.0,
                     'policy commands of the new planner')
    resumed = min(s for s in policy_steps() if s > gone_to)
    probe.spin_until(lambda: any(r.msg.outcome != EpisodeEvent.OUTCOME_STARTED
                                 for r in events), 25.0, 'the end of the episode')
    end = next(r.msg for r in events if r.msg.outcome != EpisodeEvent.OUTCOME_STARTED)
    assert sim.wait(10.0) == 0, bed.logs()

    # With no planner the ego stops and the episode would time out: it passed, so the new
    # planner's commands were applied. The fallbacks are those before the first planner was
    # heard, while no planner ran, and after the restart only steps whose answer came late
    # (counted; how many is a timing of the machine, not bounded here). Discovery is
    # pairwise, so the probe can hear the new planner a few steps before the simulator
    # does: those steps are fallbacks with no late answer, which this test cannot see
    # (``discovery`` of them are allowed). In 7 runs on a 2-core machine none were
    # needed: the fallbacks fell 2 to 48 below the bound without ``discovery``.
    discovery = 5
    assert end.outcome == EpisodeEvent.OUTCOME_PASSED, end
    assert end.policy == 'rule_based'
    assert end.fallback_steps >= gone_to - gone_from + 1
    after = end.steps - resumed
    assert after >= 30
    assert end.fallback_steps <= (first_policy + 1 + (resumed - last) + discovery
                                  + end.late_commands), (
        f'fallbacks without a late answer after the restart: {end}')
    after_speeds = [r.msg.ego.speed for r in states if r.msg.step > resumed]
    assert max(after_speeds) > gone[-1][1].ego.speed + 1.0
    assert end.rejected_commands == 0


def test_sim_restarted_under_running_planner(bed: RosTestbed) -> None:
    """A new simulator (same seed) is served by the same planner from episode 0, step 0."""
    seed, episodes = 10_000, 2
    probe = bed.make_probe()
    states = probe.subscribe('traffic_state', TrafficState)
    cmds = probe.subscribe('accel_cmd', AccelCommand)
    planner = bed.start('tmaml_planner', 'planner_node', {'policy': 'rule_based'},
                        'planner_node')
    probe.wait_matched(sub_topic='accel_cmd')
    params = {'mode': 'lockstep', 'seed': seed, 'num_episodes': episodes}
    # The first simulator runs in real time so that it is still mid-episode when killed (in
    # lockstep it would finish both episodes before the probe has discovered it).
    sim_a = bed.start('intersection_sim', 'sim_node',
                      {**params, 'mode': 'realtime', 'rate_hz': 20.0,
                       'results_path': str(bed.tmp / 'a.jsonl')}, 'sim_a')
    probe.spin_until(lambda: any(r.msg.step >= 20 for r in states), 15.0,
                     'the first simulator to reach step 20')
    bed.kill(sim_a)
    assert not read_results(bed.tmp / 'a.jsonl'), 'episode 0 finished before the kill'
    n_cmds = len(cmds)

    results_b = bed.tmp / 'b.jsonl'
    sim_b = bed.start('intersection_sim', 'sim_node',
                      {**params, 'results_path': str(results_b)}, 'sim_b')
    probe.spin_until(lambda: sim_b.poll() is not None, 25.0, 'the new simulator to finish')
    assert sim_b.returncode == 0, bed.logs()
    assert planner.poll() is None, 'the planner process did not survive'

    # The probe only watches: the planner's writer keeps the last 10 commands, so a probe
    # that falls behind the lockstep run (a loaded machine) may miss some. What it saw of
    # the new run reaches the last episode; the simulator's results
    # below are the complete record.
    later = [(r.msg.episode_id, r.msg.step, r.msg.source) for r in cmds[n_cmds:]]
    # Copies of the first state delivered late (discovery) are answered 'stale'; the
    # simulator ignores fallbacks to superseded copies and steps on the fresh copy's answer.
    odd = [(r.msg.episode_id, r.msg.step, r.msg.reason) for r in cmds[n_cmds:]
           if r.msg.source != AccelCommand.SOURCE_POLICY]
    assert all(reason.startswith('stale') and step == 0 for _, step, reason in odd), odd
    assert later and later[-1][0] == episodes - 1, later[-5:]
    results = read_results(results_b)
    assert [(r['episode_id'], r['seed']) for r in results] == [(0, seed), (1, seed + 1)]
    for r in results:
        assert r['fallback_steps'] == 0 and r['rejected_commands'] == 0, r
    # The planner started afresh for the new run: the episodes match an in-process run.
    got = [{k: r[k] for k in ('episode_id', 'seed', 'outcome', 'steps', 'episode_return')}
           for r in results]
    assert got == reference_episodes(seed, episodes), stale_build_note()


def test_realtime_sim_waits_for_a_planner_before_episode_0(bed: RosTestbed) -> None:
    """No state goes out until a planner is there; then episode 0 is driven from step 0."""
    probe = bed.make_probe()
    states = probe.subscribe('traffic_state', TrafficState)
    events = probe.subscribe('episode_event', EpisodeEvent)
    sim = bed.start('intersection_sim', 'sim_node',
                    {'mode': 'realtime', 'rate_hz': 20.0, 'time_scale': 2.0, 'seed': 14,
                     'num_episodes': 1, 'planner_wait_s': 60.0}, 'sim_node')
    probe.wait_matched(sub_topic='traffic_state')
    probe.spin_for(2.0)      # a subscriber alone (like a bag recorder) is not a planner
    assert not states and not events, 'the simulator started without a planner'
    assert 'waiting up to 60 s for a planner' in bed.log_path('sim_node').read_text()
    bed.start('tmaml_planner', 'planner_node', {'policy': 'rule_based'}, 'planner_node')
    probe.spin_until(lambda: any(r.msg.outcome != EpisodeEvent.OUTCOME_STARTED
                                 for r in events), 40.0, 'the end of episode 0')
    assert sim.wait(10.0) == 0, bed.logs()
    end = next(r.msg for r in events if r.msg.outcome != EpisodeEvent.OUTCOME_STARTED)
    log = bed.log_path('sim_node').read_text()
    assert 'episode 0: a planner is connected' in log
    assert 'episode 0: the planner answered after' in log     # step 0 was the planner's
    assert states[0].msg.step == 0
    # No step waited for the planner to come up: step 0 waited for its answer (the log line
    # above; before the first answer was awaited, the first 10 steps were lost here). Later
    # steps may still be driven by a stop when the machine is loaded and an answer misses
    # its 25 ms (6 of them in one CI run): how many is a timing, not asserted. What is
    # asserted is the accounting: every late answer is counted against a step a fallback
    # drove, never against one a command drove.
    assert end.late_commands <= end.fallback_steps, end
    assert end.rejected_commands == 0 and end.mismatched_commands == 0, end
    assert end.policy == 'rule_based' and end.outcome == EpisodeEvent.OUTCOME_PASSED


def test_realtime_sim_without_a_planner_stops_comfortably_counted(bed: RosTestbed) -> None:
    """After planner_wait_s the episode runs anyway: every step a counted comfortable stop."""
    results = bed.tmp / 'results.jsonl'
    sim = bed.start('intersection_sim', 'sim_node',
                    {'mode': 'realtime', 'rate_hz': 50.0, 'time_scale': 5.0, 'seed': 14,
                     'num_episodes': 1, 'planner_wait_s': 1.0,
                     'results_path': str(results)}, 'sim_node')
    assert sim.wait(40.0) == 0, bed.logs()
    (end,) = read_results(results)
    assert end['fallback_steps'] == end['steps'] > 0, end
    assert end['outcome'] == EpisodeEvent.OUTCOME_TIMEOUT and end['duration'] == \
        pytest.approx(30.0)
    assert 'episode 0: no planner after 1.' in bed.log_path('sim_node').read_text()


def test_realtime_simulated_time_follows_the_wall_clock(bed: RosTestbed) -> None:
    """rate_hz 20 at time_scale 1: 0.05 s decision periods, simulated time never ahead."""
    probe = bed.make_probe()
    states = probe.subscribe('traffic_state', TrafficState)
    bed.start('intersection_sim', 'sim_node',
              {'mode': 'realtime', 'rate_hz': 20.0, 'seed': 14, 'num_episodes': 0,
               'planner_wait_s': 0.0}, 'sim_node')
    probe.spin_until(lambda: len(states) >= 60, 20.0, '60 states')
    first, last = states[0].msg, states[-1].msg
    assert last.episode_id == first.episode_id, 'seed choice: one episode in the window'
    steps = last.step - first.step
    assert steps >= 59
    simulated = last.sim_time - first.sim_time
    assert simulated == pytest.approx(steps * 0.05)
    # The states' stamps are the simulator's wall clock at publish. Timers fire late, never
    # early, so simulated time cannot run ahead of them; the slack covers a late first tick
    # (at the old 0.1 s a step, simulated time ran twice as fast as the wall clock).
    wall = (last.header.stamp.sec - first.header.stamp.sec
            + (last.header.stamp.nanosec - first.header.stamp.nanosec) * 1e-9)
    assert simulated <= wall + 0.25, (simulated, wall)
    assert 'shipped policies were trained at 0.1 s' in bed.log_path('sim_node').read_text()
