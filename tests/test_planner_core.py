"""PlannerCore: the defined behaviour for every kind of input (DESIGN.md section 9)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from intersection_sim.env import IntersectionEnv
from tmaml_planner.features import FRAME_SIZE, make_frame
from tmaml_planner.planner_core import (
    COMFORTABLE_STOP,
    SOURCE_FALLBACK,
    SOURCE_POLICY,
    PlannerCore,
)

K = 4


class StubPolicy:
    """Test double: records every call and answers ``value`` (or ``value(step)``)."""

    name = 'stub'

    def __init__(self, k=K, value=0.5, stable_slots=False):
        self.k = k
        self.stable_slots = stable_slots
        self.value = value
        self.calls = []
        self.resets = 0

    def reset(self):
        self.resets += 1

    def act(self, snap, state):
        self.calls.append((snap.episode_id, snap.step, state.copy()))
        return self.value(snap.step) if callable(self.value) else self.value


def episode(seed: int, episode_id: int, steps: int = 8):
    env = IntersectionEnv()
    snaps = [env.reset(seed=seed, options={'episode_id': episode_id})[0]]
    for _ in range(steps - 1):
        snaps.append(env.step(1.0)[0])
    return snaps


@pytest.fixture(scope='module')
def ep0():
    return episode(seed=21, episode_id=0)


@pytest.fixture(scope='module')
def ep1():
    return episode(seed=22, episode_id=1)


def stacked(*snaps):
    return np.concatenate([make_frame(s) for s in snaps])


def test_policy_command_on_a_good_state(ep0):
    pol = StubPolicy(value=1.25)
    core = PlannerCore(pol)
    cmd = core.on_state(ep0[0])
    assert cmd is not None
    assert (cmd.episode_id, cmd.step, cmd.acceleration) == (0, 0, 1.25)
    assert cmd.source == SOURCE_POLICY
    assert cmd.policy == 'stub' and cmd.reason == ''
    (_, _, state), = pol.calls
    assert state.shape == (K * FRAME_SIZE,)
    np.testing.assert_array_equal(state, stacked(*[ep0[0]] * K))
    core.on_state(ep0[1])
    np.testing.assert_array_equal(pol.calls[-1][2], stacked(ep0[0], ep0[0], ep0[0], ep0[1]))
    assert core.stats.policy_commands == 2


def test_duplicate_step_returns_the_same_command_without_calling_the_policy(ep0):
    pol = StubPolicy(value=lambda step: 0.1 * step)
    core = PlannerCore(pol)
    core.on_state(ep0[0])
    first = core.on_state(ep0[1])
    again = core.on_state(ep0[1])
    assert again is first
    assert again.acceleration == pytest.approx(0.1)
    assert len(pol.calls) == 2
    assert core.stats.duplicates == 1


def test_older_step_is_dropped_and_counted(ep0):
    pol = StubPolicy()
    core = PlannerCore(pol)
    for s in ep0[:4]:
        core.on_state(s)
    assert core.on_state(ep0[1]) is None
    assert core.stats.out_of_order == 1
    assert len(pol.calls) == 4
    cmd = core.on_state(ep0[4])
    assert cmd is not None and cmd.step == 4
    # the late state was not pushed into the buffer
    np.testing.assert_array_equal(pol.calls[-1][2], stacked(*ep0[1:5]))


def test_step_zero_of_the_same_episode_id_resets_buffer_and_policy(ep0):
    restarted = episode(seed=99, episode_id=0, steps=1)[0]      # a restarted simulator
    assert restarted.episode_id == 0 and restarted.step == 0 and restarted != ep0[0]
    pol = StubPolicy()
    core = PlannerCore(pol)
    for s in ep0[:4]:
        core.on_state(s)
    resets = pol.resets
    cmd = core.on_state(restarted)
    assert cmd is not None and cmd.source == SOURCE_POLICY and cmd.step == 0
    assert pol.resets == resets + 1
    np.testing.assert_array_equal(pol.calls[-1][2], stacked(*[restarted] * K))


@pytest.mark.parametrize('age', [2.0, -2.0])       # stale, or stamped ahead of the clock
def test_a_restarted_simulator_whose_step_0_came_late_is_served_from_its_step_1(ep0, age):
    """A restarted simulator's late step 0, then its step 1: answered, not dropped.

    The old simulator reached step 5; the new one's step 0 is answered stale (or future)
    and it steps on that fallback; its step 1 is older than 5 but is the new run's.
    """
    new = episode(seed=99, episode_id=0, steps=3)
    pol = StubPolicy()
    core = PlannerCore(pol)
    for s in ep0[:6]:
        core.on_state(s)
    late = core.on_state(new[0], age=age)
    assert late is not None and late.source == SOURCE_FALLBACK and late.step == 0
    resets = pol.resets
    cmd = core.on_state(new[1])
    assert cmd is not None and (cmd.step, cmd.source) == (1, SOURCE_POLICY)
    assert pol.resets == resets + 1 and core.stats.out_of_order == 0
    np.testing.assert_array_equal(pol.calls[-1][2], stacked(*[new[1]] * K))
    # Then ordering is back: an older step of the new run is dropped again.
    assert core.on_state(new[2]).step == 2
    assert core.on_state(new[1]) is None
    assert core.stats.out_of_order == 1


def test_a_late_copy_of_step_0_does_not_restart_a_running_episode(ep0):
    """A stale step 0 after the episode moved on changes nothing for the steps that follow."""
    pol = StubPolicy()
    core = PlannerCore(pol)
    for s in ep0[:3]:
        core.on_state(s)
    assert core.on_state(ep0[0], age=2.0).source == SOURCE_FALLBACK
    resets = pol.resets
    cmd = core.on_state(ep0[3])
    assert cmd is not None and cmd.step == 3 and pol.resets == resets
    np.testing.assert_array_equal(pol.calls[-1][2], stacked(*ep0[:4]))


def test_new_episode_id_resets_buffer_and_policy(ep0, ep1):
    pol = StubPolicy()
    core = PlannerCore(pol)
    for s in ep0[:3]:
        core.on_state(s)
    resets = pol.resets
    cmd = core.on_state(ep1[3])                  # joined mid-episode: step 3 of a new id
    assert cmd is not None and (cmd.episode_id, cmd.step) == (1, 3)
    assert pol.resets == resets + 1
    np.testing.assert_array_equal(pol.calls[-1][2], stacked(*[ep1[3]] * K))


@pytest.mark.parametrize('age', [0.51, 5.0, math.inf, math.nan])
def test_stale_state_gives_a_comfortable_stop_then_recovers(ep0, age):
    pol = StubPolicy(value=2.0)
    core = PlannerCore(pol, max_state_age=0.5)
    core.on_state(ep0[0])
    core.on_state(ep0[1])
    stale = core.on_state(ep0[2], age=age)
    assert stale is not None
    assert stale.source == SOURCE_FALLBACK
    assert stale.acceleration == COMFORTABLE_STOP == -1.0
    assert 'stale' in stale.reason
    assert (stale.episode_id, stale.step) == (0, 2)
    assert len(pol.calls) == 2
    assert core.stats.reasons == {'stale': 1}
    good = core.on_state(ep0[3], age=0.1)
    assert good is not None and good.source == SOURCE_POLICY and good.acceleration == 2.0


def test_a_fresh_copy_of_a_step_answered_stale_gets_a_policy_answer(ep0):
    # A late-delivered old copy, then the simulator's resend of the same step.
    pol = StubPolicy(value=2.0)
    core = PlannerCore(pol, max_state_age=0.5)
    stale = core.on_state(ep0[0], age=1.2)
    assert stale.source == SOURCE_FALLBACK and not pol.calls
    fresh = core.on_state(ep0[0], age=0.01)
    assert fresh.source == SOURCE_POLICY and fresh.acceleration == 2.0
    assert core.stats.duplicates == 0 and len(pol.calls) == 1
    assert core.on_state(ep0[0]) is fresh          # a plain duplicate again
    nxt = core.on_state(ep0[1])
    # The buffer holds step 0 once, as if the stale copy had never come.
    np.testing.assert_array_equal(pol.calls[-1][2], stacked(*[ep0[0]] * (K - 1), ep0[1]))
    assert nxt.step == 1


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_policy_output_gives_a_fallback(ep0, bad):
    pol = StubPolicy(value=lambda step: bad if step == 1 else 0.5)
    core = PlannerCore(pol)
    core.on_state(ep0[0])
    cmd = core.on_state(ep0[1])
    assert cmd is not None
    assert cmd.source == SOURCE_FALLBACK and cmd.acceleration == -1.0
    assert math.isfinite(cmd.acceleration)
    assert 'non-finite' in cmd.reason
    nxt = core.on_state(ep0[2])
    assert nxt is not None and nxt.source == SOURCE_POLICY and nxt.acceleration == 0.5


def test_on_invalid_without_ids_answers_the_step_after_the_last_one(ep0):
    core = PlannerCore(StubPolicy())
    first = core.on_invalid('decode: garbage')
    assert (first.episode_id, first.step) == (0, 0)
    for s in ep0[:4]:
        core.on_state(s)
    cmd = core.on_invalid('invalid: others[0].speed is nan')
    assert (cmd.episode_id, cmd.step) == (0, 4)
    assert cmd.source == SOURCE_FALLBACK and cmd.acceleration == -1.0
    assert cmd.reason == 'invalid: others[0].speed is nan'
    # Bad input does not move the current step: the next garbage is labelled 4 again.
    assert core.on_invalid('invalid: again').step == 4
    explicit = core.on_invalid('invalid: layout', episode_id=3, step=9)
    assert (explicit.episode_id, explicit.step) == (3, 9)
    assert core.stats.fallbacks == 4
    assert core.stats.reasons == {'decode': 1, 'invalid': 3}


def test_garbage_labelled_next_step_does_not_turn_the_genuine_state_into_a_duplicate(ep0):
    """Undecodable bytes get 'last step + 1'; the genuine state of that step gets the policy."""
    pol = StubPolicy(value=2.0)
    core = PlannerCore(pol)
    for s in ep0[:3]:
        core.on_state(s)
    garbage = core.on_invalid('malformed: cannot deserialise 7 bytes')
    assert (garbage.step, garbage.source) == (3, SOURCE_FALLBACK)
    genuine = core.on_state(ep0[3])
    assert genuine.source == SOURCE_POLICY and genuine.step == 3
    assert core.stats.duplicates == 0


@pytest.mark.parametrize('kind', ['invalid', 'stale', 'future'])
def test_a_bad_state_with_a_huge_step_does_not_stall_the_episode(ep0, kind):
    """One unusable state of step 4294967295 is answered; the genuine states still are."""
    pol = StubPolicy(value=2.0)
    core = PlannerCore(pol, max_state_age=0.5, max_state_lead=0.5)
    core.on_state(ep0[0])
    huge = replace(ep0[1], step=4294967295)
    if kind == 'invalid':
        bad = core.on_invalid('invalid: others[0].x is nan', huge.episode_id, huge.step)
    else:
        bad = core.on_state(huge, age=5.0 if kind == 'stale' else -3600.0)
    assert bad.source == SOURCE_FALLBACK and bad.step == 4294967295
    assert bad.reason.startswith(kind)
    for s in ep0[1:4]:
        cmd = core.on_state(s)
        assert cmd is not None and cmd.source == SOURCE_POLICY and cmd.step == s.step
    assert core.stats.out_of_order == 0


@pytest.mark.parametrize(('age', 'source'), [(-0.4, SOURCE_POLICY), (-0.6, SOURCE_FALLBACK),
                                             (-3600.0, SOURCE_FALLBACK),
                                             (-1e9, SOURCE_FALLBACK)])
def test_a_state_stamped_ahead_of_the_clock_beyond_the_bound_gets_a_fallback(ep0, age,
                                                                             source):
    core = PlannerCore(StubPolicy(value=2.0), max_state_lead=0.5)
    cmd = core.on_state(ep0[0], age=age)
    assert cmd.source == source
    if source == SOURCE_FALLBACK:
        assert cmd.reason.startswith('future: state is stamped') and '(limit 0.500 s)' in \
            cmd.reason
        assert core.on_state(ep0[0], age=0.0).source == SOURCE_POLICY   # a good copy: used


@pytest.mark.ros
def test_on_message_validates_ages_and_answers_as_planner_node_does(ep0):
    """The node's path for a decoded message and for undecodable bytes, without ROS."""
    msgs = pytest.importorskip('tmaml_msgs.msg')
    from intersection_sim.conversions import snapshot_to_msg

    def msg(snap, sec=100, nanosec=0):
        return snapshot_to_msg(snap, msgs.TrafficState, msgs.VehicleState,
                               stamp=_Time(sec, nanosec))

    now = 100 * 10**9 + 100_000_000                       # 0.1 s after the stamps
    core = PlannerCore(StubPolicy(value=2.0), max_state_age=0.5, max_state_lead=0.5)
    assert core.on_message(msg(ep0[0]), now).source == SOURCE_POLICY
    bad = msg(ep0[1])
    bad.others[0].speed = math.nan
    cmd = core.on_message(bad, now)
    assert (cmd.step, cmd.source) == (1, SOURCE_FALLBACK)
    assert cmd.reason.startswith('invalid: others[0].speed is nan')
    assert core.on_message(msg(ep0[1], sec=-5), now).reason.startswith('stale: ')
    assert core.on_message(msg(ep0[1], sec=2**31 - 1), now).reason.startswith('future: ')
    garbage = core.on_malformed(7, 'Fast CDR exception')
    assert garbage.reason == 'malformed: cannot deserialise 7 bytes (Fast CDR exception)'
    assert (garbage.step, garbage.source) == (1, SOURCE_FALLBACK)
    good = core.on_message(msg(ep0[1]), now)
    assert (good.step, good.source, good.acceleration) == (1, SOURCE_POLICY, 2.0)
    assert core.on_message(msg(ep0[2]), now).step == 2
    assert core.on_message(msg(ep0[1]), now) is None       # older: dropped


def _Time(sec, nanosec):  # noqa: N802 - stands for builtin_interfaces/Time
    from builtin_interfaces.msg import Time
    return Time(sec=sec, nanosec=nanosec)
