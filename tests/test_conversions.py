"""Snapshot <-> tmaml_msgs conversion and validation (needs the built workspace)."""

import json
import math
from dataclasses import replace

import pytest
from builtin_interfaces.msg import Time
from std_msgs.msg import Header

from intersection_sim.conversions import (
    MAX_OTHERS,
    PLAUSIBLE,
    InvalidMessageError,
    command_from_msg,
    command_to_msg,
    result_from_msg,
    result_to_msg,
    snapshot_from_msg,
    snapshot_to_msg,
)
from intersection_sim.engine import SimConfig
from intersection_sim.env import IntersectionEnv
from intersection_sim.scenario import ScenarioConfig
from intersection_sim.state import SOURCE_FALLBACK, Command, EpisodeResult, Outcome
from tmaml_msgs.msg import AccelCommand, EpisodeEvent, TrafficState, VehicleState

pytestmark = pytest.mark.ros

FLOAT_FIELDS = ('x', 'y', 'yaw', 'speed', 'acceleration', 'length', 'width', 'path_s')


@pytest.fixture(scope='module')
def snapshots():
    env = IntersectionEnv()
    snaps = [env.reset(seed=8, options={'episode_id': 5})[0]]
    for _ in range(30):
        snaps.append(env.step(1.5)[0])
    # a yielding flag and an extra lane value survive too
    last = snaps[-1]
    snaps.append(replace(last, others=(replace(last.others[0], yielding=True, lane=1),)
                         + last.others[1:]))
    return snaps


def to_msg(snap):
    return snapshot_to_msg(snap, TrafficState, VehicleState, stamp=Time(sec=12, nanosec=5))


def test_round_trip_is_exact(snapshots):
    for snap in snapshots:
        msg = to_msg(snap)
        assert msg.header.frame_id == 'map'
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 5)
        assert snapshot_from_msg(msg) == snap             # every float bit for bit
    assert any(o.yielding for o in snapshots[-1].others)


@pytest.mark.parametrize('value', [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize('field', FLOAT_FIELDS)
@pytest.mark.parametrize('who', ['ego', 'others[1]'])
def test_non_finite_float_is_refused_naming_the_field(snapshots, who, field, value):
    msg = to_msg(snapshots[0])
    vehicle = msg.ego if who == 'ego' else msg.others[1]
    setattr(vehicle, field, value)
    with pytest.raises(InvalidMessageError, match=rf'^{re_escape(who)}\.{field} is '):
        snapshot_from_msg(msg)


@pytest.mark.parametrize('value', [1e154, -1e300, 1.7976931348623157e308])
@pytest.mark.parametrize('field', FLOAT_FIELDS)
def test_finite_but_implausible_values_are_refused_naming_the_field(snapshots, field, value):
    """A finite huge value (1e154 m/s crashed the rule's stopping-distance check)."""
    msg = to_msg(snapshots[0])
    setattr(msg.others[1], field, value)
    with pytest.raises(InvalidMessageError,
                       match=rf'^others\[1\]\.{field} is .* outside the plausible range'):
        snapshot_from_msg(msg)


def test_every_simulated_state_is_plausible():
    """The bounds leave room: no state of 60 simulated episodes comes near them."""
    env = IntersectionEnv(SimConfig(scenario=ScenarioConfig(layouts=('A', 'B', 'C'))))
    worst = dict.fromkeys(PLAUSIBLE, 0.0)
    for seed in range(60):
        snap, _ = env.reset(seed=seed)
        done = False
        while not done:
            for v in (snap.ego, *snap.others):
                for name in PLAUSIBLE:
                    worst[name] = max(worst[name], abs(getattr(v, name)))
            snap, _, term, trunc, _ = env.step(3.0 if seed % 2 else -0.5 + (snap.step % 7))
            done = term or trunc
    for name, (_, bound) in PLAUSIBLE.items():
        assert worst[name] < 0.5 * bound, (name, worst[name])


def re_escape(s: str) -> str:
    return s.replace('[', r'\[').replace(']', r'\]')


@pytest.mark.parametrize('value', [math.nan, math.inf])
def test_non_finite_sim_time_is_refused(snapshots, value):
    msg = to_msg(snapshots[0])
    msg.sim_time = value
    with pytest.raises(InvalidMessageError, match='sim_time'):
        snapshot_from_msg(msg)


def test_negative_speed(snapshots):
    msg = to_msg(snapshots[0])
    msg.others[0].speed = -0.1
    with pytest.raises(InvalidMessageError, match=r'others\[0\]\.speed is negative'):
        snapshot_from_msg(msg)
    msg = to_msg(snapshots[0])
    msg.ego.speed = -2.0
    with pytest.raises(InvalidMessageError, match=r'^ego\.speed'):
        snapshot_from_msg(msg)


@pytest.mark.parametrize(('who', 'field', 'value'), [
    ('ego', 'length', 0.0), ('ego', 'width', 0.0), ('others[2]', 'length', 0.0),
    ('others[2]', 'width', -1.0),
])
def test_zero_or_negative_size(snapshots, who, field, value):
    msg = to_msg(snapshots[0])
    setattr(msg.ego if who == 'ego' else msg.others[2], field, value)
    with pytest.raises(InvalidMessageError, match=rf'^{re_escape(who)}\.{field} '):
        snapshot_from_msg(msg)


def test_unknown_layout(snapshots):
    msg = to_msg(snapshots[0])
    msg.layout = 'Z'
    with pytest.raises(InvalidMessageError, match=r"layout 'Z'.*\['A', 'B', 'C'\]"):
        snapshot_from_msg(msg)


def test_route_above_2(snapshots):
    msg = to_msg(snapshots[0])
    msg.others[1].route = 3
    with pytest.raises(InvalidMessageError, match=r'others\[1\]\.route is 3'):
        snapshot_from_msg(msg)
    msg = to_msg(snapshots[0])
    msg.ego.route = 255
    with pytest.raises(InvalidMessageError, match=r'^ego\.route is 255'):
        snapshot_from_msg(msg)


def test_duplicate_ids(snapshots):
    msg = to_msg(snapshots[0])
    msg.others[2].id = msg.others[0].id
    with pytest.raises(InvalidMessageError, match=r'others\[2\]\.id .*duplicate'):
        snapshot_from_msg(msg)
    msg = to_msg(snapshots[0])
    msg.others[1].id = msg.ego.id                         # another vehicle claims the ego id
    with pytest.raises(InvalidMessageError, match=r'others\[1\]\.id .*duplicate'):
        snapshot_from_msg(msg)


def test_too_many_vehicles(snapshots):
    msg = to_msg(snapshots[0])
    template = msg.others[0]
    msg.others = [VehicleState(id=i + 1, x=template.x, y=template.y, speed=1.0, length=4.0,
                               width=1.8) for i in range(MAX_OTHERS + 1)]
    with pytest.raises(InvalidMessageError, match=f'{MAX_OTHERS + 1} vehicles'):
        snapshot_from_msg(msg)


def test_outcome_values_are_the_episode_event_constants():
    for name in ('STARTED', 'PASSED', 'COLLISION', 'TIMEOUT'):
        assert Outcome[name] == getattr(EpisodeEvent, f'OUTCOME_{name}')
    assert {o.label for o in Outcome} == {'started', 'passed', 'collision', 'timeout',
                                          'log_ended', 'running'}


@pytest.mark.parametrize('min_ttc', [1.25, math.inf])
def test_episode_result_round_trip_is_exact(min_ttc):
    res = EpisodeResult(episode_id=4, seed=1234, outcome=Outcome.COLLISION, layout='B',
                        num_vehicles=5, policy='actor', steps=77, duration=7.7,
                        episode_return=-12.5, min_ttc=min_ttc, max_abs_jerk=30.0,
                        fallback_steps=2, rejected_commands=1, duplicate_commands=3,
                        late_commands=4, mismatched_commands=5)
    msg = result_to_msg(res, EpisodeEvent, stamp=Time(sec=3, nanosec=4))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (3, 4, 'map')
    assert msg.outcome == EpisodeEvent.OUTCOME_COLLISION and msg.min_ttc == min_ttc
    back = result_from_msg(msg)
    assert back == res
    d = back.as_dict()
    assert d['outcome'] == 2 and d['outcome_name'] == 'collision'
    assert d['min_ttc'] == ('inf' if math.isinf(min_ttc) else min_ttc)
    assert float(json.loads(json.dumps(d, allow_nan=False))['min_ttc']) == min_ttc


def test_an_unknown_outcome_code_is_kept_and_named_unknown():
    msg = EpisodeEvent(outcome=9)
    assert result_from_msg(msg).as_dict()['outcome_name'] == 'unknown (9)'


def test_command_to_msg_and_back():
    """The planner's command goes out field by field; the simulator reads it back."""
    header = Header(stamp=Time(sec=8, nanosec=9), frame_id='map')
    planned = Command(episode_id=2, step=6, acceleration=-1.0, source=SOURCE_FALLBACK,
                      policy='rule_based', reason='stale state')
    msg = command_to_msg(planned, AccelCommand, header)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (8, 9, 'map')
    assert (msg.episode_id, msg.step, msg.acceleration, msg.source, msg.policy, msg.reason) == \
        (2, 6, -1.0, AccelCommand.SOURCE_FALLBACK, 'rule_based', 'stale state')
    back = command_from_msg(msg)
    assert back == Command(episode_id=2, step=6, acceleration=-1.0, source=SOURCE_FALLBACK,
                           policy='rule_based', reason='stale state', stamp=(8, 9))
    assert back.fallback is True and command_from_msg(AccelCommand()).fallback is False


def test_a_refused_acceleration_is_named_briefly():
    from intersection_sim.conversions import check_acceleration

    assert check_acceleration(1.0) == ''
    assert check_acceleration(1e308) == 'acceleration 1e+308 m/s^2 outside [-6.0, 3.0]'
    assert check_acceleration(3.5) == 'acceleration 3.5 m/s^2 outside [-6.0, 3.0]'
    assert check_acceleration(math.nan) == 'non-finite acceleration nan'
