"""The safety gate: closed-form cases, and a gated rusher that no longer collides."""

import math

import numpy as np
import pytest

from intersection_sim.env import IntersectionEnv
from intersection_sim.layout import ROUTE_STRAIGHT, get_layout
from intersection_sim.reward import ACTION_MAX, ACTION_MIN
from intersection_sim.scenario import Driver, Task, VehicleSpec
from intersection_sim.state import Outcome
from tmaml_planner.safety_gate import (
    GateConfig,
    SafetyGate,
    arrival_time,
    deployed_gate,
    deployment_warning,
    trained_gate,
)

LENGTH = 4.6
EGO_HALF = 4.5 / 2
ZONE = get_layout('A').conflicts[(0, ROUTE_STRAIGHT)]
NON_YIELDING = Driver(desired_speed=8.0, speed_noise=0.0, headway=1.2, a_max=1.5, b_comf=2.0,
                      min_gap=2.0, yields=False, reaction_distance=30.0)


def vehicle(dist_to_zone: float, speed: float = 8.0) -> VehicleSpec:
    """Return a non-yielding straight-going vehicle, front ``dist_to_zone`` m from its zone."""
    return VehicleSpec(lane=0, route=ROUTE_STRAIGHT,
                       path_s=ZONE.other_in - dist_to_zone - LENGTH / 2, speed=speed,
                       length=LENGTH, width=1.9, driver=NON_YIELDING)


def snapshot(ego_front_to_zone: float, ego_speed: float, vehicles=()):
    task = Task(layout='A', ego_s=ZONE.ego_in - ego_front_to_zone - EGO_HALF,
                ego_speed=ego_speed, vehicles=tuple(vehicles))
    env = IntersectionEnv()
    return env, env.reset(options={'task': task})[0]


def test_arrival_time_closed_forms():
    assert arrival_time(0.0, 3.0, 1.0, 10.0) == 0.0
    assert arrival_time(10.0, 5.0, 0.0, 10.0) == pytest.approx(2.0)
    assert arrival_time(8.0, 0.0, 1.0, 10.0) == pytest.approx(4.0)       # d = a t^2 / 2
    assert arrival_time(30.0, 10.0, 2.0, 10.0) == pytest.approx(3.0)     # at the cap
    assert arrival_time(10.0, 4.0, -1.0, 10.0) == math.inf              # stops after 8 m
    assert arrival_time(6.0, 4.0, -1.0, 10.0) == pytest.approx(2.0)     # 4t - t^2/2 = 6
    assert arrival_time(1.0, 0.0, 0.0, 10.0) == math.inf


def test_a_non_yielding_vehicle_one_second_from_the_zone_means_no_entry():
    gate = SafetyGate()
    _, snap = snapshot(10.0, 5.0, [vehicle(8.0)])          # 8 m at 8 m/s: 1 s away
    d = gate.filter(snap, ACTION_MAX)
    assert d.vetoed and d.acceleration <= 0.0
    assert d.reason.startswith('gate: stop before the zone') and '\n' not in d.reason
    # Whatever it proposes, the ego stays out while the vehicle crosses.
    for proposal in np.linspace(ACTION_MIN, ACTION_MAX, 10):
        assert gate.filter(snap, float(proposal)).acceleration <= max(proposal, 0.0)


def test_a_clear_road_means_no_veto():
    gate = SafetyGate()
    _, empty = snapshot(10.0, 5.0)
    _, passed = snapshot(10.0, 5.0, [vehicle(-30.0)])      # its rear is past the zone
    for snap in (empty, passed):
        assert gate.conflicts(snap) == []
        for proposal in np.linspace(ACTION_MIN, ACTION_MAX, 19):
            d = gate.filter(snap, float(proposal))
            assert d.acceleration == proposal and not d.vetoed and d.reason == ''


def test_a_stopped_ego_inside_a_zone_is_never_held_there():
    gate = SafetyGate()
    _, snap = snapshot(-1.0, 0.0, [vehicle(16.0)])         # front 1 m inside, car 2 s away
    for proposal in (ACTION_MIN, -1.0, 0.0):
        d = gate.filter(snap, proposal)
        assert d.vetoed and d.acceleration > 0.0 and 'clear the zone' in d.reason


def test_the_speed_is_capped_at_what_the_prediction_assumes():
    gate = SafetyGate(GateConfig(speed_cap=6.0))
    _, snap = snapshot(30.0, 5.95, [vehicle(200.0)])
    d = gate.filter(snap, ACTION_MAX)
    assert d.vetoed and 5.95 + d.acceleration * 0.1 == pytest.approx(6.0)
    assert 'speed capped' in d.reason


def test_a_gated_rusher_waits_for_the_crossing_vehicles_and_passes():
    task = Task(layout='A', ego_s=34.0, ego_speed=4.0,
                vehicles=(vehicle(15.0), vehicle(34.6)))
    env = IntersectionEnv()
    gate = SafetyGate()

    def episode(act):
        snap = env.reset(options={'task': task})[0]
        snaps, vetoes = [], 0
        while True:
            a = act(snap)
            if isinstance(a, tuple):
                a, vetoed = a
                vetoes += vetoed
            snaps.append(snap)
            snap, _, term, trunc, info = env.step(a)
            if term or trunc:
                return snaps, info['outcome'], vetoes

    _, rushed, _ = episode(lambda s: ACTION_MAX)
    assert rushed == Outcome.COLLISION
    snaps, outcome, vetoes = episode(
        lambda s: (lambda d: (d.acceleration, d.vetoed))(gate.filter(s, ACTION_MAX)))
    assert outcome == Outcome.PASSED and vetoes > 0
    for s in snaps:                         # never inside while a vehicle is in its zone
        occupied = any(o.path_s + 0.5 * o.length > ZONE.other_in
                       and o.path_s - 0.5 * o.length < ZONE.other_out for o in s.others)
        inside = (s.ego.path_s + EGO_HALF > ZONE.ego_in
                  and s.ego.path_s - EGO_HALF < ZONE.ego_out)
        assert not (occupied and inside), s.step


class Rush:
    """A policy that always floors it."""

    name, k, stable_slots = 'rush', 1, False

    def reset(self) -> None:
        pass

    def act(self, snap, state) -> float:
        return ACTION_MAX


def test_the_planner_core_sends_the_gates_command_with_its_reason():
    from tmaml_planner.planner_core import PlannerCore
    _, snap = snapshot(10.0, 5.0, [vehicle(8.0)])
    gated = PlannerCore(Rush(), gate=SafetyGate())
    cmd = gated.on_state(snap)
    assert cmd.acceleration <= 0.0 and cmd.reason.startswith('gate: stop before the zone')
    assert gated.stats.vetoes == 1 and gated.stats.fallbacks == 0
    plain = PlannerCore(Rush()).on_state(snap)
    assert plain.acceleration == ACTION_MAX and plain.reason == ''


def test_gated_bank_evaluation_counts_vetoes_and_removes_the_rushers_collisions():
    from tmaml_planner.evaluation import run_banked, summary
    from tmaml_planner.rollout import always_go
    seeds = list(range(1000, 1040))

    def make(n):
        return always_go

    plain = summary('rush', run_banked(seeds, make, 1, None, 64, None))
    gated = summary('rush', run_banked(seeds, make, 1, None, 16, SafetyGate()))
    assert plain['collision_rate'] > 0 and plain['vetoes_per_episode'] == 0
    assert gated['collision_rate'] < plain['collision_rate']
    assert gated['vetoes_per_episode'] > 0 and 0 < gated['vetoed_episode_share'] <= 1


def test_regression_a_fast_ego_is_not_braked_into_the_zone():
    """Found on the fast-ego stress bank (seed 960174): no overshoot into the zone.

    A stop planned to the last centimetre overshot into the zone, and the gate then
    cleared it into the oncoming car.
    """
    from tmaml_planner.evaluation import BANKS, evaluate
    fast = BANKS['fast-ego']
    assert 960174 in fast.seeds() and fast.config().scenario.ego_speed == (5.0, 10.0)
    ep, = evaluate('rule_tuned', [960174], config=fast.config(), gate=SafetyGate())
    assert ep.outcome == Outcome.PASSED


@pytest.mark.parametrize('seed', [900309, 901459])
def test_regression_the_gated_tuned_rule_does_not_creep_into_the_zone(seed):
    """Found by scripts/gate_eval.py: the ego no longer creeps into the zone.

    The stop command's braking faded near the stop point, the ego crept into the zone and
    the gate then made it clear the zone into oncoming traffic.
    """
    from tmaml_planner.evaluation import evaluate
    ep, = evaluate('rule_tuned', [seed], gate=SafetyGate())
    assert ep.outcome == Outcome.PASSED and ep.vetoes > 0


def test_a_gated_rollout_executes_the_gates_commands_and_records_the_proposals():
    """The gate as part of the environment (``TrainConfig.train_gate``).

    The simulator drives the gate's commands (the same episode as those commands ungated),
    the recorded transitions keep the policy's proposals, and ``vetoes`` counts the steps
    where the two differ.
    """
    from tmaml_planner.rollout import always_go, run_episodes
    seeds = list(range(1000, 1012))
    commands: dict[int, list[float]] = {}

    class Logging:
        gate = SafetyGate()

        def filter(self, snap, proposal):
            d = self.gate.filter(snap, proposal)
            commands.setdefault(snap.episode_id, []).append(d.acceleration)
            return d

    gated = run_episodes(seeds, always_go, 4, record=True, gate=Logging())
    assert [e.seed for e in gated] == seeds
    vetoed = 0
    for i, ep in enumerate(gated):
        sent = np.array(commands[i])
        assert len(sent) == ep.steps == len(ep.actions)
        assert np.all(ep.actions == np.float32(ACTION_MAX))         # the proposals
        assert ep.vetoes == int(np.sum(sent != ACTION_MAX))
        vetoed += ep.vetoes

        it = iter(sent)
        again = run_episodes([ep.seed], lambda states, snaps, it=it: np.array([next(it)]), 4,
                             record=True)[0]
        assert (again.outcome, again.steps) == (ep.outcome, ep.steps)
        assert again.episode_return == pytest.approx(ep.episode_return, abs=1e-9)
        np.testing.assert_array_equal(again.states, ep.states)
        np.testing.assert_array_equal(again.actions, sent.astype(np.float32))
    assert vetoed > 0
    assert all(ep.vetoes == 0 for ep in run_episodes(seeds[:3], always_go, 4))


@pytest.mark.parametrize(('metadata', 'gate'), [
    ({}, None),                                                  # a rule, a bag-trained actor
    ({'train_config': {'train_gate': False, 'gate': {'margin_before': 0.0}}}, None),
    ({'train_config': {'train_gate': True}}, GateConfig()),     # before the margins were set
    ({'train_config': {'train_gate': True, 'gate': {'margin_before': 0, 'margin_after': 0.0,
                                                    'speed_cap': 10.0}}},
     GateConfig(margin_before=0.0, margin_after=0.0)),
])
def test_the_gate_a_checkpoint_was_trained_behind(metadata, gate):
    assert trained_gate(metadata) == gate


def test_a_bag_trained_actor_ran_no_gate_and_a_bad_gate_record_is_named():
    gated = {'train_gate': True, 'gate': {'margin_before': 0.0}}
    assert trained_gate({'source': 'bags', 'train_config': gated}) is None
    assert trained_gate({'source': 'adapted', 'train_config': gated}) == GateConfig(
        margin_before=0.0)
    for gate, needle in (('fast', 'must be a mapping'),
                         ({'margin_before': 'soon'}, 'margins must be numbers'),
                         ({'margin_after': -1.0}, 'train_config.gate.margin_after must be in')):
        with pytest.raises(ValueError, match=needle):
            trained_gate({'train_config': {'train_gate': True, 'gate': gate}})


def test_a_policy_trained_behind_the_gate_is_flagged_when_deployed_otherwise():
    zero = GateConfig(margin_before=0.0, margin_after=0.0)
    # Trained ungated: any deployment is as measured.
    for deployed in (None, GateConfig(), zero):
        assert deployment_warning('p', None, deployed) is None
    # Trained behind 0 s / 0 s: behind that gate, fine; without it or behind others, not.
    assert deployment_warning('p', zero, zero) is None
    assert deployment_warning('p', zero, GateConfig(margin_before=0, margin_after=0,
                                                    speed_cap=8.0)) is None
    off = deployment_warning('p', zero, None)
    assert off is not None and 'runs here without it' in off
    assert off.endswith('set safety_gate:=true gate_margin_before_s:=0 gate_margin_after_s:=0')
    other = deployment_warning('p', zero, GateConfig())
    assert other is not None and 'behind margins 1 s / 0.5 s' in other
    assert other.endswith('set gate_margin_before_s:=0 gate_margin_after_s:=0')
    # The advice is exact: a margin that :g would round is given in full.
    odd = GateConfig(margin_before=0.1234567891, margin_after=0.5)
    assert deployment_warning('p', odd, GateConfig()).endswith(
        'set gate_margin_before_s:=0.1234567891 gate_margin_after_s:=0.5')


def test_a_policy_runs_behind_its_training_margins_unless_told_otherwise():
    """deployed_gate: the training margins under as_trained, the deployment's otherwise."""
    configured = GateConfig(margin_before=2.0, margin_after=1.5, speed_cap=8.0)
    trained = GateConfig(margin_before=0.0, margin_after=0.25)
    assert deployed_gate(configured, trained) == GateConfig(margin_before=0.0,
                                                            margin_after=0.25, speed_cap=8.0)
    assert deployed_gate(configured, trained, as_trained=False) == configured
    for as_trained in (True, False):     # trained ungated: the deployment's margins
        assert deployed_gate(configured, None, as_trained) == configured
    # Each policy so run is as trained: nothing to warn about.
    assert deployment_warning('p', trained, deployed_gate(configured, trained)) is None
