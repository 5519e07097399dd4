"""scripts/gated_proposals.py: a checkpoint's proposals behind the gate against always-go."""

from __future__ import annotations

import json

import numpy as np
import pytest
from script_loader import load_script

from intersection_sim.state import Outcome


@pytest.fixture(scope='module')
def gp():
    return load_script('gated_proposals')


def test_the_figures_are_those_of_the_episodes_and_proposals(gp):
    class E:
        def __init__(self, outcome, duration, vetoes=0):
            self.outcome, self.duration, self.vetoes = int(outcome), duration, vetoes
    p, c = Outcome.PASSED, Outcome.COLLISION
    mine = [E(p, 10.0, 4), E(p, 9.0, 2), E(c, 3.0, 0), E(p, 8.0, 0)]
    rush = [E(p, 9.0, 6), E(p, 9.0, 6), E(p, 9.0, 6), E(p, 9.5, 6)]
    proposals = np.array([3.0, 2.95, 1.0, -1.0, 0.0])
    speeds = np.array([2.0, 9.8, 5.0, 3.0, 10.0])
    r = gp.compare(mine, proposals, speeds, rush)
    assert r['scenarios_both_passed'] == 3          # the collision is left out
    assert r['mean_time_s'] == pytest.approx(9.0)
    assert r['always_go_mean_time_s'] == pytest.approx(27.5 / 3)
    assert r['slower_share'] == pytest.approx(1 / 3) and r['faster_share'] == pytest.approx(1 / 3)
    assert r['vetoes_per_episode'] == 1.5 and r['always_go_vetoes_per_episode'] == 6
    assert r['full_acceleration_share'] == pytest.approx(2 / 5)
    assert r['braking_share'] == pytest.approx(2 / 5)
    assert r['mean_proposal_under_cap'] == pytest.approx(1.0)    # 3.0, 1.0, -1.0
    assert r['proposal_quantiles'] == pytest.approx([1.0, 2.98, 3.0])
    f = gp.rusher_figures(mine)
    assert f['mean_episode_time_s'] == pytest.approx(7.5)
    assert f['pass_rate'] == 0.75 and f['collision_rate'] == 0.25
    assert f['vetoes_per_episode'] == 1.5


def test_rushers_are_driven_behind_the_gate(gp, capsys):
    out = gp.main(['--rushers', '2.84', '0', '--scenarios', '2'])
    assert out['policies'] == {} and list(out['rushers']) == ['3', '2.84', '0']
    # Ungated, coasting at the start speed passes these scenarios (in about 19 s); behind the
    # gate, proposing 0 is vetoed (the gate brakes) and a stopped ego proposing 0 never moves
    # again: timeouts.
    stopped = out['rushers']['0']
    assert stopped['pass_rate'] == 0 and stopped['mean_episode_time_s'] == pytest.approx(30.0)
    assert stopped['vetoes_per_episode'] > 0
    assert out['rushers']['3']['pass_rate'] == 1.0
    assert 'rusher at 2.84 m/s^2' in capsys.readouterr().out


def test_a_shipped_checkpoint_on_three_scenarios(gp, capsys):
    out = gp.main(['--policies', 't_ddpg', '--scenarios', '3'])
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last == json.loads(json.dumps(out))
    r = out['policies']['t_ddpg']
    assert out['scenarios'] == 3 and out['gate'] == [0.0, 0.0]
    assert 0 <= r['full_acceleration_share'] <= 1 and 0 <= r['braking_share'] <= 1
    assert r['always_go_vetoes_per_episode'] > 0       # always-go is vetoed somewhere


def test_bad_input_is_refused_with_the_option_named(gp):
    with pytest.raises(SystemExit, match='--gate-margin-before must be in'):
        gp.main(['--policies', 't_ddpg', '--gate-margin-before', '-1'])
    with pytest.raises(SystemExit, match=r'--limited-rushers must be accelerations in \[-6, 3'):
        gp.main(['--rushers', '3.5'])
    with pytest.raises(SystemExit, match=r'must be accelerations in \[-6, 3\] m/s\^2, got \[-7'):
        gp.main(['--limited-rushers', '-7'])
    with pytest.raises(SystemExit, match="--bank 'tests' is not a bank; one of validation"):
        gp.main(['--rushers', '2', '--bank', 'tests'])
    with pytest.raises(SystemExit, match='--speed-limit must be a speed above 0'):
        gp.main(['--limited-rushers', '2', '--speed-limit', '0'])
    with pytest.raises(SystemExit, match='nothing to compare'):
        gp.main([])
    with pytest.raises(SystemExit, match='not a checkpoint'):
        gp.main(['--policies', 'rule_tuned', '--scenarios', '1'])


def test_a_limited_rusher_holds_the_speed_limit(gp, capsys):
    """Held up to the limit: never above it, and the product reward charges always-go."""
    out = gp.main(['--limited-rushers', '3', '--scenarios', '4'])
    free, held = out['rushers']['3'], out['rushers']['3 up to 10 m/s']
    assert held['over_limit_share'] == 0 and held['pass_rate'] == 1.0
    # Always-go speeds past 10 m/s where no conflict is pending, and pays for it.
    assert free['over_limit_share'] > 0
    assert held['mean_episode_time_s'] >= free['mean_episode_time_s']
    assert held['product_return'] > free['product_return']
    assert 'rusher at 3 m/s^2 up to 10 m/s:' in capsys.readouterr().out


def test_the_limited_constant_policy_in_closed_form(gp):
    from tmaml_planner.rollout import constant

    class Ego:
        def __init__(self, speed):
            self.speed = speed

    class Snap:
        def __init__(self, speed):
            self.ego = Ego(speed)
    snaps = [Snap(v) for v in (0.0, 9.85, 10.0, 12.0, 80.0)]
    a = constant(3.0, up_to=10.0)(np.zeros((5, 1)), snaps)
    # Full acceleration far below the limit; what reaches it in 0.1 s near it; braking back
    # above it, at most at -6 m/s^2.
    assert a == pytest.approx([3.0, 1.5, 0.0, -6.0, -6.0])
    assert constant(3.0)(np.zeros((5, 1)), snaps) == pytest.approx([3.0] * 5)
