"""The few-shot deployment protocol (issue 11, item 3) and the ``meta`` preset's claims."""

from pathlib import Path

import numpy as np
import pytest
import torch
from script_loader import load_script

from intersection_sim.tasks import EVAL_EPISODE_OFFSET, make_task
from tmaml_planner.learning.agents import Exploration
from tmaml_planner.learning.few_shot import few_shot, load_trained, run_task
from tmaml_planner.learning.sim_training import Trainer, config_from_dict
from tmaml_planner.learning.task_adaptation import adapt_policy, task_data
from tmaml_planner.metrics import summarize

ROOT = Path(__file__).resolve().parents[1]
TINY = {'episodes': 8, 'warmup_steps': 300, 'eval_every': 8, 'test_bank_size': 2,
        'parallel_episodes': 2, 'replay_size': 20_000, 'updates_per_step': 0.05,
        'train_tasks': 6, 'ddpg': {'hidden': [32, 32], 'batch_size': 32},
        'maml': {'tasks_per_meta_update': 2, 'task_states': 16, 'critic_fit_steps': 3,
                 'inner_lr': 0.5}}


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
    out = {}
    for algorithm, extra in (('t_maml_ddpg', {'adaptation': 'task_critic'}), ('t_ddpg', {})):
        d = tmp_path_factory.mktemp(algorithm)
        cfg = config_from_dict({**TINY, 'algorithm': algorithm,
                                'maml': {**TINY['maml'], **extra}})
        tr = Trainer(cfg, d, tensorboard=False)
        tr.train(progress=False)
        tr.save_policy(d / 'policy.pt')
        out[algorithm] = d
    return out


def test_load_trained_needs_a_training_state(trained):
    d = trained['t_maml_ddpg']
    agent, cfg = load_trained(d / 'train_state.pt')
    assert cfg.maml.adaptation == 'task_critic' and cfg.train_tasks == 6
    ref = Trainer(cfg, d, tensorboard=False).agent
    for a, b in zip(agent.critic.parameters(), ref.critic.parameters(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match='planner checkpoints do not hold'):
        load_trained(d / 'policy.pt')


@pytest.mark.parametrize('algorithm', ['t_maml_ddpg', 't_ddpg'])
def test_networks_pt_adapts_as_the_training_state_does(trained, algorithm, tmp_path):
    """The archived networks.pt is enough to redo the K-shot protocol, to the bit."""
    from tmaml_planner.checkpoint import load_checkpoint, save_checkpoint
    from tmaml_planner.learning.few_shot import TARGETS, export_networks
    state = trained[algorithm] / 'train_state.pt'
    slim = export_networks(state, tmp_path / 'networks.pt')
    full_agent, full_cfg = load_trained(state)
    agent, cfg = load_trained(slim)
    assert cfg == full_cfg
    for name in ('actor', 'critic', 'actor_target', 'critic_target'):
        for a, b in zip(getattr(agent, name).parameters(),
                        getattr(full_agent, name).parameters(), strict=True):
            assert torch.equal(a, b)
    meta_cfg = load_trained(trained['t_maml_ddpg'] / 'train_state.pt')[1].maml
    task = make_task('C', 2)
    kw = {'shots': (0, 2), 'eval_episodes': 6, 'adaptation': meta_cfg, 'seed': 3}
    assert few_shot(agent, cfg, task, **kw) == few_shot(full_agent, full_cfg, task, **kw)
    # A networks.pt exported before it kept the targets is refused with the fix.
    data = load_checkpoint(slim)
    old = {k: v for k, v in data['agent'].items() if k not in TARGETS}
    save_checkpoint(tmp_path / 'old.pt', data['metadata'], {'agent': old})
    with pytest.raises(ValueError, match='holds no target networks.*Export it again'):
        load_trained(tmp_path / 'old.pt')


@pytest.mark.parametrize('algorithm', ['t_maml_ddpg', 't_ddpg'])
def test_k_shot_rows_follow_the_protocol(trained, algorithm):
    agent, cfg = load_trained(trained[algorithm] / 'train_state.pt')
    meta_cfg = load_trained(trained['t_maml_ddpg'] / 'train_state.pt')[1].maml
    task = make_task('C', 1)
    rows = few_shot(agent, cfg, task, shots=(0, 1, 2), eval_episodes=12,
                    adaptation=meta_cfg, seed=0)
    assert [r['shots'] for r in rows] == [0, 1, 2]
    assert all(r['scenarios'] == 12 and r['task'] == 'C/1' for r in rows)
    # K = 0 is the unadapted actor on the task's evaluation episodes.
    eps = run_task(agent.actor, cfg, task, task.eval_episodes(12))
    assert all(e.seed % 100_000 >= EVAL_EPISODE_OFFSET for e in eps)
    want = summarize([e.as_dict() for e in eps], policy='x')
    assert rows[0]['pass_rate'] == want['pass_rate']
    assert rows[0]['support_steps'] == rows[0]['gradient_steps'] == 0
    # The support sets are nested, counted, and take the same gradient steps per model.
    assert 0 < rows[1]['support_steps'] < rows[2]['support_steps']
    assert rows[1]['gradient_steps'] == rows[2]['gradient_steps'] == \
        meta_cfg.critic_fit_steps + 1
    # The adaptation changes the actor; the agent itself is left as it was.
    before = [p.detach().clone() for p in agent.actor.parameters()]
    again = few_shot(agent, cfg, task, shots=(0, 1, 2), eval_episodes=12,
                     adaptation=meta_cfg, seed=0)
    assert again == rows                                         # deterministic
    assert all(torch.equal(a, b) for a, b in zip(before, agent.actor.parameters(),
                                                   strict=True))
    # One support episode moves the actor's actions on the task's states.
    sup = run_task(agent.actor, cfg, task, [0],
                   noise=(Exploration.of(cfg.ddpg, 0.1), np.random.default_rng(0)))
    adapted = adapt_policy(agent, task_data(agent, sup, cfg.reward_scale), meta_cfg)
    with torch.no_grad():
        s = torch.as_tensor(sup[0].states)
        assert float((adapted(s) - agent.actor(s)).abs().max()) > 1e-3


def test_task_episodes_run_in_the_simulator_the_run_trained_in(trained):
    from dataclasses import replace

    from intersection_sim.engine import SimConfig
    from intersection_sim.reward import PRODUCT_REWARD
    from tmaml_planner.rollout import run_episodes, task_episodes
    agent, cfg = load_trained(trained['t_ddpg'] / 'train_state.pt')
    product = replace(cfg, reward='product')
    task = make_task('population', 2)
    eps = run_task(agent.actor, product, task, [50_000, 50_001])
    seeds, gens = task_episodes([(task, 50_000), (task, 50_001)])

    def act(states, _):
        with torch.no_grad():
            return agent.actor(torch.as_tensor(states))[:, 0].numpy().astype(np.float64)

    want = run_episodes(seeds, act, cfg.frames, config=SimConfig(reward=PRODUCT_REWARD),
                        scenarios=gens)
    assert [e.episode_return for e in eps] == [e.episode_return for e in want]
    paper = run_task(agent.actor, cfg, task, [50_000, 50_001])
    assert [e.episode_return for e in paper] != [e.episode_return for e in eps]


def _script(name):
    """Import ``scripts/<name>.py`` as a module."""
    return load_script(name, f'script_{name}_meta')


def _experiments():
    return _script('experiments')


def test_meta_preset_trains_every_run_on_the_task_families():
    ex = _experiments()
    p = ex.make_preset('meta')
    assert not p.population and p.episodes == 2000
    labels = [r.label for r in p.runs]
    for label in ('T-MAML-DDPG', 'T-DDPG', 'DDPG', 'T-MAML-DDPG shared critic'):
        assert labels.count(label) == 5
    assert labels.count('T-MAML-DDPG first order') == 3
    for r in p.runs:
        assert ('train_tasks', ex.META_TRAIN_TASKS) in r.overrides
        assert (('maml.adaptation', 'task_critic') in r.overrides) == (
            r.label in ('T-MAML-DDPG', 'T-MAML-DDPG first order'))
    assert ex.FEW_SHOT_ADAPTATION.adaptation == 'task_critic'
    assert labels.count(ex.META_GATED) == 5


def test_the_gated_stack_trains_on_the_task_families_as_one_population(tmp_path):
    """Issue 10's gated stack on the task families: its overrides, a population, trained."""
    ex = _experiments()
    p = ex.make_preset('meta')
    rows = [r for r in p.runs if r.label == ex.META_GATED]
    assert [r.seed for r in rows] == [0, 1, 2, 3, 4]
    # Its five seeds are one task; every other row keeps one run per task.
    tasks = ex.plan_tasks(p.runs, p.trains_population)
    assert sorted(len(t) for t in tasks) == [1] * (len(p.runs) - 5) + [5]
    assert next(t for t in tasks if len(t) == 5) == rows
    # The learning grid's cap branch, less its varied yielding (the tasks vary it), on the
    # training tasks.
    stack = dict(ex.learning_row(ex.META_GATED_BASE))
    assert stack.pop('yield_share') == (0.0, 1.0)
    assert dict(rows[0].overrides) == {**stack, 'train_tasks': ex.META_TRAIN_TASKS}
    assert stack['train_gate'] and stack['updates_per_step'] == 1.0
    assert ('action_repeat', 3) not in rows[0].overrides
    # A tiny version of it trains, two seeds in one population, with its flags.
    tiny = ex.with_changes(rows[0].overrides, (
        ('episodes', 4), ('warmup_steps', 150), ('eval_every', 4), ('test_bank_size', 2),
        ('parallel_episodes', 2), ('replay_size', 5000), ('updates_per_step', 0.05),
        ('ddpg.hidden', (16, 16)), ('ddpg.batch_size', 16)))
    runs = [ex.Run('meta', ex.META_GATED, 't_ddpg', s, tiny) for s in (0, 1)]
    outs = [tmp_path / r.name for r in runs]
    assert [(o.rc, o.members) for o in ex.train_population(runs, outs)] == [(0, 2)] * 2
    for o in outs:
        agent, cfg = load_trained(o / 'train_state.pt')
        assert cfg.train_gate and cfg.train_tasks == ex.META_TRAIN_TASKS
        assert cfg.yield_share is None and cfg.ddpg.td3 and cfg.warmup_policy == 'rule_tuned'
        assert (o / 'policy.pt').exists()


def test_claims_hold_only_when_the_interval_clears_zero():
    ex = _experiments()
    seeds = [0, 1, 2, 3, 4]

    def entry(pass_rates):
        return {'seed': seeds, 'pass_rate': list(pass_rates), 'collision_rate': [0.0] * 5,
                'mean_return': [0.0] * 5, 'support_steps': [0.0] * 5}

    base = np.array([0.5, 0.6, 0.55, 0.52, 0.58])
    per_seed = {
        # T-MAML-DDPG gains 0.1 +- a little from K = 0 to K = 10 on every set
        'T-MAML-DDPG': {s: {0: entry(base), 10: entry(base + [0.1, 0.12, 0.09, 0.11, 0.1])}
                        for s in ex.FEW_SHOT_SETS},
        # T-DDPG: no gain, and lower everywhere
        'T-DDPG': {s: {0: entry(base - 0.2), 10: entry(base - 0.2)} for s in ex.FEW_SHOT_SETS},
        # first order: a noisy gain around the second order's
        'T-MAML-DDPG first order': {'population': {
            0: entry(base), 10: entry(base + [0.3, -0.1, 0.2, 0.0, 0.1])}},
    }
    claims = {c['claim']: c for c in ex.meta_claims({'per_seed': per_seed}, {})}
    adapt = claims['T-MAML-DDPG adapts from 10 episodes of a new task (population, 1 actor step)']
    assert adapt['verdict'] == 'holds' and adapt['difference'][0] == pytest.approx(0.104)
    assert claims['it adapts more than T-DDPG fine-tuned the same way (B, 1 actor step)'][
        'verdict'] == 'holds'
    # The 10-step rows are not in this data: no verdict.
    assert claims['T-MAML-DDPG adapts from 10 episodes of a new task (C, 10 actor steps)'][
        'verdict'].startswith('not measured')
    assert claims['T-MAML-DDPG generalises better than T-DDPG to layout C, K=0'][
        'verdict'] == 'holds'
    assert claims['second order matters (population)']['verdict'] == 'not shown'
    flipped = {'T-MAML-DDPG': per_seed['T-DDPG'], 'T-DDPG': per_seed['T-MAML-DDPG']}
    claims = {c['claim']: c for c in ex.meta_claims({'per_seed': flipped}, {})}
    assert claims['T-MAML-DDPG generalises better than T-DDPG to 5 vehicles, K=0'][
        'verdict'] == 'contradicted'
    assert claims['second order matters (population)']['verdict'].startswith('not measured')
    # Fewer than 3 seeds give no verdict either way.
    two = {label: {s: {k: {key: v[:2] for key, v in d.items()} for k, d in by_k.items()}
                   for s, by_k in sets.items()} for label, sets in per_seed.items()}
    claims = ex.meta_claims({'per_seed': two}, {})
    assert all(c['verdict'].startswith('not measured') for c in claims)


def test_generalisation_table_has_a_cell_per_set_and_k():
    ex = _experiments()
    table = [{'policy': 'T-DDPG', 'set': s, 'shots': k, 'pass_rate': (0.5 + k / 100, 0.4, 0.6)}
             for s in ex.FEW_SHOT_SETS for k in (0, 10)]
    lines = ex.generalisation_markdown(table)
    header = next(x for x in lines if x.startswith('| model'))
    assert header.count('K=0') == header.count('K=10') == len(ex.FEW_SHOT_SETS)
    row = next(x for x in lines if x.startswith('| T-DDPG'))
    assert row.count('50.0 [40.0, 60.0]') == row.count('60.0 [40.0, 60.0]') == 4
    # No episode times (results made before the report kept them): no table of them.
    assert not any('mean episode time' in x for x in lines)
    # A gated row passes everywhere: its episode times are the second table.
    table += [{'policy': 'gated', 'set': s, 'shots': k, 'pass_rate': (1.0, 1.0, 1.0),
               'mean_episode_time_s': (10.0 - k / 10, 9.0, 11.0)}
              for s in ex.FEW_SHOT_SETS for k in (0, 10)]
    lines = ex.generalisation_markdown(table)
    times = lines[next(i for i, x in enumerate(lines) if 'mean episode time' in x):]
    assert [x.split(' |')[0] for x in times if x.startswith('| ') and '---' not in x][1:] \
        == ['| gated']
    row = next(x for x in times if x.startswith('| gated'))
    assert row.count('10.00 [9.00, 11.00]') == row.count('9.00 [9.00, 11.00]') == 4


# ==== The deployment study (scripts/deployment_study.py) ===================================
def _study():
    return _script('deployment_study')


def test_study_reference_setting_is_the_protocols_adaptation(trained):
    st = _study()
    ref = st.SETTINGS[0]
    proto = st.experiments.FEW_SHOT_ADAPTATION
    assert (ref.inner_lr, ref.actor_steps, ref.critic_fit_steps) == (
        proto.inner_lr, 1, proto.critic_fit_steps)
    path = trained['t_ddpg'] / 'train_state.pt'
    rows = st.study_task(str(path), 'C', 1, 3)
    assert [r['setting'] for r in rows if r['shots'] == 0] == [None]
    assert {(r['setting'], r['shots']) for r in rows if r['shots']} == {
        (s.name, k) for s in st.SETTINGS for k in st.SHOTS}
    # The reference rows are the few-shot protocol's, K = 0 included.
    agent, cfg = load_trained(path)
    want = few_shot(agent, cfg, make_task('C', 0), shots=(0, *st.SHOTS), eval_episodes=3,
                    adaptation=proto, steps=1, seed=cfg.seed)
    got = [r for r in rows if r['setting'] in (None, ref.name)]
    assert [(r['shots'], r['pass_rate'], r['mean_return']) for r in got] == [
        (r['shots'], r['pass_rate'], r['mean_return']) for r in want]


def test_study_selects_on_the_training_tasks_and_tests_on_held_out_ones():
    st = _study()
    a, b = st.SETTINGS[0].name, st.SETTINGS[1].name
    kmax = max(st.SHOTS)

    def rows(base, gain_a, gain_b):
        out = []
        for t, p in enumerate(base):
            out.append({'task': f't{t}', 'shots': 0, 'pass_rate': p, 'setting': None})
            for name, g in ((a, gain_a), (b, gain_b)):
                for k in st.SHOTS:
                    out.append({'task': f't{t}', 'shots': k, 'pass_rate': p + g[t],
                                'setting': name})
        for s in st.SETTINGS[2:]:       # the other settings change nothing
            for t, p in enumerate(base):
                out += [{'task': f't{t}', 'shots': k, 'pass_rate': p, 'setting': s.name}
                        for k in st.SHOTS]
        return out

    per_run = {}
    for seed in range(3):
        # b gains on the training tasks, a on the held-out ones: b is selected.
        per_run[('M', seed, 'train')] = rows([0.5, 0.7], [0.0, 0.0], [0.1, 0.05 + seed / 100])
        per_run[('M', seed, 'C')] = rows([0.6, 0.8], [0.2, 0.1], [-0.1, -0.1])
    out = st.summarise(per_run, ['C'])
    assert out['selected'] == {'M': b} and out['select_shots'] == kmax
    row = next(r for r in out['table'] if r['set'] == 'C' and r['setting'] == b
               and r['shots'] == kmax)
    assert row['gain'][0] == pytest.approx(-0.1) and row['seeds'] == 3
    assert st.verdict(row['gain'], 3) == 'hurts'
    train_b = next(r for r in out['table'] if r['set'] == 'train' and r['setting'] == b
                   and r['shots'] == kmax)
    # per seed (0.1 + 0.05 + seed / 100) / 2: 0.075, 0.08, 0.085
    assert train_b['gain'][0] == pytest.approx(0.08)
    assert st.verdict(train_b['gain'], 3) == 'helps'
    assert train_b['unadapted'][0] == pytest.approx(0.6)
    assert st.verdict(train_b['gain'], 2).startswith('not measured')
    # A run that lacks a task's adapted rows is an error, not a silent mean.
    broken = {**per_run, ('M', 0, 'C'): [r for r in per_run[('M', 0, 'C')]
                                        if not (r['task'] == 't1' and r['setting'] == a)]}
    with pytest.raises(ValueError, match='do not cover'):
        st.summarise(broken, ['C'])


def test_figures_only_for_comparisons_the_preset_makes(tmp_path):
    """An ablation figure needs its ablation's runs: the main models alone are not one."""
    ex = _experiments()
    rng = np.random.default_rng(0)

    def curve():
        return {k: rng.normal(size=6) for k in ('mean_return', 'first_scenario_return',
                                                'pass_rate')}

    curves = {label: [curve(), curve()] for label in ('T-MAML-DDPG', 'T-DDPG')}
    made = ex.make_figures(curves, tmp_path, 'meta')
    assert 'fig6_tddpg_vs_tmaml.png' in made and (tmp_path / 'fig6_tddpg_vs_tmaml.png').exists()
    assert not [f for f in made if f.startswith('ablation')]
    assert 'fig1_ddpg_vs_tddpg.png' not in made          # no DDPG runs
    curves['T-MAML-DDPG first order'] = [curve()]
    made = ex.make_figures(curves, tmp_path, 'meta')
    assert [f for f in made if f.startswith('ablation')] == ['ablation_order.png']
