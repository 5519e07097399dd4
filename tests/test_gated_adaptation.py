"""scripts/gated_adaptation.py: the adaptation it measures and the gains it reports."""

from __future__ import annotations

import pytest
import torch
from script_loader import load_script

from intersection_sim.state import Outcome
from intersection_sim.tasks import make_task
from tmaml_planner.learning.few_shot import run_task

script = load_script('gated_adaptation')


def test_old_networks_load_with_their_targets_set_to_the_online_networks(gated_networks,
                                                                         tmp_path):
    """The archived networks.pt this study read predate the targets; a newer one has its own."""
    from tmaml_planner.checkpoint import load_checkpoint, save_checkpoint
    from tmaml_planner.learning.few_shot import TARGETS, load_trained
    data = load_checkpoint(gated_networks)
    old = tmp_path / 'networks.pt'
    save_checkpoint(old, data['metadata'],
                    {'agent': {k: v for k, v in data['agent'].items() if k not in TARGETS}})
    agent, cfg = script.load_adaptable(str(old))
    assert cfg.train_gate
    for online in ('actor', 'critic'):
        a, t = getattr(agent, online), getattr(agent, f'{online}_target')
        for (ka, va), (kt, vt) in zip(a.state_dict().items(), t.state_dict().items(),
                                      strict=True):
            assert ka == kt and torch.equal(va, vt)
    agent, _ = script.load_adaptable(gated_networks)
    want, _ = load_trained(gated_networks)
    for name in ('actor_target', 'critic_target'):
        got = getattr(agent, name).state_dict()
        assert all(torch.equal(v, getattr(want, name).state_dict()[k]) for k, v in got.items())
    assert any(not torch.equal(v, agent.critic.state_dict()[k])
               for k, v in agent.critic_target.state_dict().items())


def test_one_run_gives_every_actor_on_the_same_fresh_episodes(gated_networks):
    rows = script.study_run(gated_networks, tasks=1, shots=1, eval_episodes=3)
    names = {r['policy'] for r in rows}
    assert names == {script.UNADAPTED, script.ALWAYS_GO,
                     *(script.variant(src, f) for src in ('C', 'control')
                       for f in script.FITS)}
    assert all(r['task'] == 'C/0' and r['scenarios'] == 3 for r in rows)
    # The unadapted row is the run's actor on the task's first evaluation episodes, behind
    # the gate it trained behind (run_task applies it).
    agent, cfg = script.load_adaptable(gated_networks)
    task = make_task('C', 0)
    eps = run_task(agent.actor, cfg, task, task.eval_episodes(3))
    want = sum(e.outcome == Outcome.PASSED for e in eps) / 3
    got = next(r for r in rows if r['policy'] == script.UNADAPTED)
    assert got['pass_rate'] == pytest.approx(want)
    assert got['mean_return'] == pytest.approx(sum(e.episode_return for e in eps) / 3)


def _rows(task_times: dict[str, dict[str, float]]) -> list[dict[str, object]]:
    return [{'task': t, 'policy': p, 'mean_episode_time_s': v, 'pass_rate': 1.0,
             'collision_rate': 0.0, 'support_timeouts': 1}
            for t, by in task_times.items() for p, v in by.items()]


def test_gains_are_per_seed_task_means_with_an_interval_over_seeds():
    def run(base, adapted, control):
        by = {}
        for i, t in enumerate(('C/0', 'C/1')):
            by[t] = {script.UNADAPTED: base + i, script.ALWAYS_GO: 9.0,
                     **{script.variant('C', f): adapted + i for f in script.FITS},
                     **{script.variant('control', f): control + i for f in script.FITS}}
        return _rows(by)

    runs = [run(11.0, 10.5, 10.9), run(12.0, 11.4, 11.9), run(10.0, 9.6, 9.9)]
    table = script.summarise({'X': runs})
    assert [r['fit'] for r in table] == list(script.FITS)
    r = table[0]
    assert r['seeds'] == 3 and r['support_timeouts'] == 6    # 1 per task, 2 tasks, 3 runs
    saved = [0.5, 0.6, 0.4]
    assert r['time_saved_s'][0] == pytest.approx(sum(saved) / 3)
    assert r['time_saved_s'][1] > 0 and r['verdict'] == 'helps'
    assert r['control_time_saved_s'][0] == pytest.approx(0.1)
    assert r['saved_beyond_control_s'][0] == pytest.approx(0.4)
    assert r['verdict_beyond_control'] == 'helps'
    # Unadapted minus always-go: 2.5, 3.5 and 1.5 s.
    assert r['room_s'][0] == pytest.approx(2.5)
    # Two seeds give no verdict; an interval across zero is "not shown".
    assert script.summarise({'X': runs[:2]})[0]['verdict'].startswith('not measured')
    mixed = [run(11.0, 11.2, 11.0), run(11.0, 10.8, 11.0), run(11.0, 11.0, 11.0)]
    assert script.summarise({'X': mixed})[0]['verdict'] == 'not shown'


def test_rows_that_miss_a_task_are_refused():
    rows = _rows({'C/0': {script.UNADAPTED: 10.0, 'C, fit 10': 9.0},
                  'C/1': {script.UNADAPTED: 10.0}})
    with pytest.raises(ValueError, match='do not cover the same tasks'):
        script.run_gain(rows, 'C, fit 10', script.UNADAPTED, 'mean_episode_time_s')
