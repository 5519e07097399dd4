"""The population trainer: a member trained among N is the run trained alone."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tmaml_planner.learning.agents import DDPG, MAMLDDPG, Batch, DDPGConfig, MAMLConfig
from tmaml_planner.learning.population import (
    PopulationAgent,
    PopulationTrainer,
    Stacked,
    StackedAdam,
    stack_layout,
)
from tmaml_planner.learning.sim_training import TrainConfig, Trainer, config_from_dict
from tmaml_planner.policies import ActorPolicy

TINY = {'episodes': 12, 'warmup_steps': 300, 'eval_every': 6, 'test_bank_size': 2,
        'checkpoint_every': 4, 'parallel_episodes': 2, 'replay_size': 20_000,
        'updates_per_step': 0.5, 'ddpg': {'hidden': [32, 32], 'batch_size': 32}}
TOL = 1e-5


def tiny(algorithm: str, **kw) -> TrainConfig:
    return config_from_dict({**TINY, 'algorithm': algorithm, **kw})


def rows(path: Path) -> list[list[str]]:
    """Read a CSV log without its wall-time column."""
    lines = [line.split(',') for line in path.read_text().splitlines()]
    i = lines[0].index('wall_time_s')
    return [r[:i] + r[i + 1:] for r in lines]


def member(pop: PopulationTrainer, i: int) -> dict[str, torch.Tensor]:
    return {f'{net}.{k}': v.detach() for net in pop.agent.net_names
            for k, v in pop.agent.nets[net].member(i).items()}


def close(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def run(cfg: TrainConfig, seeds: list[int], root: Path, **kw) -> PopulationTrainer:
    pop = PopulationTrainer(cfg, seeds, [root / f's{s}' for s in seeds])
    pop.train(progress=False, **kw)
    return pop


MAML = {'maml': {'tasks_per_meta_update': 2, 'task_states': 16}}
TASK_CRITIC = {'adaptation': 'task_critic', 'task_bank': 4, 'critic_fit_steps': 3}
# Issue 10's learning options together: TD3's base and correlated exploration.
TD3 = {'td3': True, 'policy_frequency': 2, 'exploration_correlation_s': 2.0}


@pytest.mark.parametrize('algorithm,bc_alpha,td3', [('t_ddpg', 0.0, False), ('ddpg', 2.5, False),
                                                    ('t_maml_ddpg', 0.0, False),
                                                    ('t_ddpg', 0.0, True),
                                                    ('t_maml_ddpg', 0.0, True),
                                                    ('t_ddpg', 0.0, 'tasks'),
                                                    ('t_maml_ddpg', 0.0, 'tasks'),
                                                    ('t_maml_ddpg', 0.0, 'task_critic')])
def test_member_of_a_population_is_the_same_run_as_alone(tmp_path, algorithm, bc_alpha, td3):
    kw = dict(MAML if algorithm == 't_maml_ddpg' else {})
    if td3 in ('tasks', 'task_critic'):      # issue 11's task families
        kw.update(train_tasks=6, episodes=24)      # their episodes are shorter
        if td3 == 'task_critic':            # a bank smaller than the tasks seen
            kw['maml'] = {**MAML['maml'], **TASK_CRITIC}
        td3 = False
    elif td3:     # with the other learning options of issue 10 too
        # The rule's warm-up episodes pass in fewer steps: more updates per step.
        kw.update(ddpg={**TINY['ddpg'], **TD3}, reward='product', reward_scale=0.01,
                  warmup_policy='rule_tuned', updates_per_step=2.0, train_gate=True,
                  action_repeat=3 if algorithm == 't_ddpg' else 1)
    cfg = tiny(algorithm, **kw)
    alone = PopulationTrainer(cfg, [0], [tmp_path / 'alone'], bc_alpha=bc_alpha)
    alone.train(progress=False)
    pop = PopulationTrainer(cfg, [2, 0, 1], [tmp_path / f'p{s}' for s in (2, 0, 1)],
                            bc_alpha=bc_alpha)
    pop.train(progress=False)
    assert alone.agent.updates[0] >= 1000
    # TD3 delays the actor (and T-MAML-DDPG's meta-updates) to every second critic update.
    assert alone.agent.actor_updates[0] >= (500 if td3 else 1000)
    if algorithm != 'ddpg':     # members bought different update counts: masked steps ran
        assert len(set(pop.agent.updates.tolist())) > 1
    if algorithm == 't_maml_ddpg':
        assert pop.agent.meta_updates[1] == alone.agent.meta_updates[0] >= (500 if td3
                                                                             else 1000)
    assert pop.agent.updates[1] == alone.agent.updates[0]
    assert close(member(alone, 0), member(pop, 1)) <= TOL
    if alone.task_critic:       # the same bank: tasks, data and fitted critics
        a, b = alone.members[0].task_meta, pop.members[1].task_meta
        assert a is not None and b is not None and list(a.bank) == list(b.bank)
        assert len(a.bank) == 4
        for name, e in a.bank.items():
            assert torch.equal(e.support.ret, b.bank[name].support.ret)
            assert close(e.query_critic, b.bank[name].query_critic) <= TOL
    for name in ('progress.csv', 'tests.csv'):             # the same episodes and tests
        assert rows(tmp_path / 'alone' / name) == rows(tmp_path / 'p0' / name)
    assert rows(tmp_path / 'p1' / 'progress.csv') != rows(tmp_path / 'p0' / 'progress.csv')


def test_population_of_one_is_the_single_trainer_up_to_rounding(tmp_path):
    """The same algorithm as DDPG.update; the same data, generators and first episodes."""
    for cfg in (DDPGConfig(hidden=(32, 32), batch_size=32),
                DDPGConfig(hidden=(32, 32), batch_size=32, td3=True, policy_frequency=2)):
        single = DDPG(48, cfg, seed=3)
        pop = PopulationAgent('t_ddpg', 48, cfg, [3], torch.device('cpu'))
        g = torch.Generator().manual_seed(0)
        for _ in range(3):
            b = Batch(torch.randn(32, 48, generator=g), torch.rand(32, 1, generator=g) * 9 - 6,
                      torch.randn(32, 1, generator=g), torch.randn(32, 48, generator=g),
                      (torch.rand(32, 1, generator=g) < 0.1).float())
            single.update(b)
            pop.update(Batch(*(t.unsqueeze(0) for t in b)), np.ones(1, bool))
        assert pop.actor_updates[0] == single.actor_updates == (1 if cfg.td3 else 3)
        for net in pop.net_names:
            for name, p in getattr(single, net).named_parameters():
                assert torch.allclose(p, pop.nets[net].member(0)[name], rtol=0,
                                      atol=1e-6), (net, name)
    # A short run: warm-up, then an iteration after 30 updates: the same episodes. (After
    # hundreds of updates the rounding differences show in the returns' third decimal:
    # Adam's normalised step amplifies them where a gradient is near zero.)
    short = tiny('t_ddpg', episodes=4, updates_per_step=0.05)
    tr = Trainer(short, tmp_path / 'single', tensorboard=False)
    tr.train(progress=False)
    run(short, [0], tmp_path)
    assert rows(tmp_path / 'single' / 'progress.csv') == rows(tmp_path / 's0' / 'progress.csv')
    # With correlated exploration (warm-up short enough to explore): the same episodes too.
    ou = tiny('t_ddpg', episodes=4, updates_per_step=0.05, warmup_steps=100,
              ddpg={**TINY['ddpg'], 'exploration_correlation_s': 2.0})
    Trainer(ou, tmp_path / 'ou_single', tensorboard=False).train(progress=False)
    run(ou, [0], tmp_path / 'ou')
    assert rows(tmp_path / 'ou_single' / 'progress.csv') == \
        rows(tmp_path / 'ou' / 's0' / 'progress.csv')
    # The tuned rule's demonstrations as the warm-up: the same episodes too.
    demo = replace(ou, warmup_steps=300, warmup_policy='rule_tuned')
    Trainer(demo, tmp_path / 'demo_single', tensorboard=False).train(progress=False)
    run(demo, [0], tmp_path / 'demo')
    assert rows(tmp_path / 'demo_single' / 'progress.csv') == \
        rows(tmp_path / 'demo' / 's0' / 'progress.csv')
    # Behind the gate: the same episodes too, and not those of the ungated run.
    gated = replace(demo, train_gate=True)
    Trainer(gated, tmp_path / 'gated_single', tensorboard=False).train(progress=False)
    run(gated, [0], tmp_path / 'gated')
    assert rows(tmp_path / 'gated_single' / 'progress.csv') == \
        rows(tmp_path / 'gated' / 's0' / 'progress.csv')
    assert rows(tmp_path / 'gated_single' / 'progress.csv') != \
        rows(tmp_path / 'demo_single' / 'progress.csv')
    white = replace(ou, ddpg=replace(ou.ddpg, exploration_correlation_s=0.0))
    Trainer(white, tmp_path / 'white', tensorboard=False).train(progress=False)
    assert rows(tmp_path / 'ou_single' / 'progress.csv') != \
        rows(tmp_path / 'white' / 'progress.csv')
    # T-MAML-DDPG: the same schedule (TD steps, meta-updates) and episodes.
    short = tiny('t_maml_ddpg', episodes=8, updates_per_step=0.05, **MAML)
    tr = Trainer(short, tmp_path / 'msingle', tensorboard=False)
    tr.train(progress=False)
    pop1 = run(short, [0], tmp_path / 'mpop')
    assert isinstance(tr.agent, MAMLDDPG) and tr.agent.meta_updates > 1
    assert pop1.agent.meta_updates[0] == tr.agent.meta_updates
    assert rows(tmp_path / 'msingle' / 'progress.csv') == \
        rows(tmp_path / 'mpop' / 's0' / 'progress.csv')
    # The task-critic step: the same schedule, episodes and bank.
    short = tiny('t_maml_ddpg', episodes=8, updates_per_step=0.05, train_tasks=6,
                 maml={**MAML['maml'], **TASK_CRITIC})
    tr = Trainer(short, tmp_path / 'tsingle', tensorboard=False)
    tr.train(progress=False)
    pop1 = run(short, [0], tmp_path / 'tpop')
    assert tr.task_meta is not None and tr.agent.meta_updates > 1
    assert pop1.agent.meta_updates[0] == tr.agent.meta_updates
    assert rows(tmp_path / 'tsingle' / 'progress.csv') == \
        rows(tmp_path / 'tpop' / 's0' / 'progress.csv')
    bank = pop1.members[0].task_meta
    assert bank is not None and list(bank.bank) == list(tr.task_meta.bank)


@pytest.mark.parametrize('first_order,unadapted', [(False, 0.0), (True, 0.0), (False, 0.7)])
def test_meta_update_is_each_members_own_second_order_update(first_order, unadapted):
    """One meta-update of a population of 2 is MAMLDDPG.meta_update of each member."""
    cfg, maml = DDPGConfig(hidden=(16, 16), activation='silu'), MAMLConfig(
        task_states=8, first_order=first_order, inner_lr=0.5, unadapted_weight=unadapted)
    singles = [MAMLDDPG(48, cfg, maml, seed=s) for s in (4, 5)]
    pop = PopulationAgent('t_maml_ddpg', 48, cfg, [4, 5], torch.device('cpu'), maml=maml)
    g = torch.Generator().manual_seed(1)
    sup, qry = torch.randn(2, 2, 8, 48, generator=g), torch.randn(2, 2, 8, 48, generator=g)
    for i, ag in enumerate(singles):
        ag.meta_update([(sup[i, t], qry[i, t]) for t in range(2)])
    pop.meta_update(sup, qry, torch.ones(2, 2), np.ones(2, bool))
    for i, ag in enumerate(singles):
        for name, p in ag.actor.named_parameters():
            assert torch.allclose(p, pop.nets['actor'].member(i)[name], rtol=0, atol=1e-6), name
    assert pop.meta_updates.tolist() == [1, 1]
    # The second-order term matters here (smooth critic, large inner step): the orders differ.
    other = PopulationAgent('t_maml_ddpg', 48, cfg, [4, 5], torch.device('cpu'),
                            maml=MAMLConfig(task_states=8, first_order=not first_order,
                                            inner_lr=0.5, unadapted_weight=unadapted))
    other.meta_update(sup, qry, torch.ones(2, 2), np.ones(2, bool))
    assert close({k: v.detach() for k, v in pop.actor.items()},
                 {k: v.detach() for k, v in other.actor.items()}) > 1e-6


@pytest.mark.parametrize('first_order', [False, True])
def test_a_masked_meta_update_steps_only_the_members_it_names(first_order):
    """A member left out of the mask is not stepped, and its data (NaN here) reaches no other."""
    cfg, maml = DDPGConfig(hidden=(16, 16), activation='silu'), MAMLConfig(
        task_states=8, first_order=first_order, inner_lr=0.5)
    singles = [MAMLDDPG(48, cfg, maml, seed=s) for s in (4, 5, 6)]
    pop = PopulationAgent('t_maml_ddpg', 48, cfg, [4, 5, 6], torch.device('cpu'), maml=maml)
    g = torch.Generator().manual_seed(2)
    sup, qry = torch.randn(3, 2, 8, 48, generator=g), torch.randn(3, 2, 8, 48, generator=g)
    sup[1], qry[1] = float('nan'), float('nan')
    weight = torch.ones(3, 2)
    weight[1] = 0.0                       # how _stack_tasks pads a member left out
    before = {k: v.detach().clone() for k, v in pop.actor.items()}
    pop.meta_update(sup, qry, weight, np.array([True, False, True]))
    for i in (0, 2):
        singles[i].meta_update([(sup[i, t], qry[i, t]) for t in range(2)])
        for name, p in singles[i].actor.named_parameters():
            assert torch.allclose(p, pop.nets['actor'].member(i)[name], rtol=0, atol=1e-6), name
    assert all(torch.equal(v[1], before[k][1]) for k, v in pop.actor.items())
    assert pop.actor_opt.steps.tolist() == [1, 0, 1]
    assert pop.meta_updates.tolist() == pop.actor_updates.tolist() == [1, 0, 1]


@pytest.mark.parametrize('first_order,unadapted', [(False, 0.0), (True, 0.0), (False, 0.7)])
def test_task_critic_meta_update_is_each_members_own(first_order, unadapted):
    """With per-task critics: one meta-update of a population is task_meta_loss's step."""
    from tmaml_planner.learning.task_adaptation import TaskData, task_meta_loss
    cfg, maml = DDPGConfig(hidden=(16, 16), activation='silu'), MAMLConfig(
        task_states=8, first_order=first_order, inner_lr=0.5, adaptation='task_critic',
        unadapted_weight=unadapted)
    singles = [MAMLDDPG(48, cfg, maml, seed=s) for s in (4, 5)]
    pop = PopulationAgent('t_maml_ddpg', 48, cfg, [4, 5], torch.device('cpu'), maml=maml)
    g = torch.Generator().manual_seed(1)
    sup, qry = torch.randn(2, 2, 8, 48, generator=g), torch.randn(2, 2, 8, 48, generator=g)
    # Each member's task critics: its own critic moved by noise, one pair per task.
    crit = [[tuple({k: v.detach() + 0.1 * torch.randn(v.shape, generator=g)
                    for k, v in ag.critic.named_parameters()} for _ in range(2))
             for _ in range(2)] for ag in singles]
    blank = torch.zeros(8, 1)
    for i, ag in enumerate(singles):
        tasks = [(TaskData(sup[i, t], blank, blank), TaskData(qry[i, t], blank, blank))
                 for t in range(2)]
        loss = task_meta_loss(ag, tasks, lambda t, i=i: crit[i][t])
        ag.actor_opt.zero_grad()
        loss.backward()
        ag.actor_opt.step()
    stacked = [tuple(pop.stack_params([crit[i][t][j] for i in range(2)]) for j in range(2))
               for t in range(2)]
    pop.meta_update(sup, qry, torch.ones(2, 2), np.ones(2, bool), stacked)
    for i, ag in enumerate(singles):
        for name, p in ag.actor.named_parameters():
            assert torch.allclose(p, pop.nets['actor'].member(i)[name], rtol=0, atol=1e-6), name
    # The task critics reach the step: the shared critic's update is another one.
    shared = PopulationAgent('t_maml_ddpg', 48, cfg, [4, 5], torch.device('cpu'), maml=maml)
    shared.meta_update(sup, qry, torch.ones(2, 2), np.ones(2, bool))
    assert close({k: v.detach() for k, v in pop.actor.items()},
                 {k: v.detach() for k, v in shared.actor.items()}) > 1e-6


@pytest.mark.parametrize('algorithm,td3', [('t_ddpg', False), ('t_maml_ddpg', False),
                                           ('t_ddpg', True), ('t_maml_ddpg', 'task_critic')])
def test_population_resumes_where_it_stopped(tmp_path, algorithm, td3):
    kw = dict(MAML if algorithm == 't_maml_ddpg' else {})
    if td3 == 'task_critic':    # the bank of tasks and critics resumes too
        kw.update(train_tasks=6, maml={**MAML['maml'], **TASK_CRITIC})
    elif td3:     # the second critic, its Adam and the target-noise generator resume too
        kw['ddpg'] = {**TINY['ddpg'], **TD3}
    cfg = tiny(algorithm, **kw)
    ref = run(cfg, [0, 1], tmp_path / 'ref')
    part = run(cfg, [0, 1], tmp_path / 'run', stop_after=6)     # stops at 6 (MAML: 8)
    at = 6 if algorithm == 't_ddpg' else 8
    assert part.episodes == at
    resumed = PopulationTrainer(cfg, [0, 1], [tmp_path / 'run' / f's{s}' for s in (0, 1)])
    assert resumed.resumed and resumed.episodes == at
    # A member's state is the single trainer's format: Trainer resumes it as well.
    single = Trainer(replace(cfg, seed=1), tmp_path / 'run' / 's1', tensorboard=False)
    assert single.resumed and single.state.episodes == at
    assert single.agent.updates == resumed.agent.updates[1]
    for name, p in single.agent.critic.named_parameters():
        assert torch.equal(p, resumed.agent.nets['critic'].member(1)[name].detach())
    if resumed.task_critic:
        mine = resumed.members[1].task_meta
        assert single.task_meta is not None and mine is not None and len(mine.bank) >= 2
        assert list(single.task_meta.bank) == list(mine.bank)
    resumed.train(progress=False)
    for i in range(2):
        assert close(member(ref, i), member(resumed, i)) <= TOL
        for name in ('progress.csv', 'tests.csv'):
            assert rows(tmp_path / 'ref' / f's{i}' / name) == \
                rows(tmp_path / 'run' / f's{i}' / name)


def test_member_policies_are_planner_checkpoints(tmp_path):
    cfg = tiny('t_ddpg', episodes=4)
    pop = run(cfg, [0, 1], tmp_path)
    states = np.random.default_rng(0).normal(size=(5, pop.agent.dim)).astype(np.float32)
    want = pop.agent.act(torch.from_numpy(np.stack([states, states])))
    for i in range(2):
        path = pop.save_policy(i, tmp_path / f'policy{i}.pt')
        policy = ActorPolicy(path)
        assert policy.k == 4 and policy.metadata['seed'] == i
        assert policy.metadata['episodes'] == 4
        with torch.no_grad():
            got = policy.actor(torch.from_numpy(states))[:, 0].numpy()
        np.testing.assert_allclose(got, want[i], atol=1e-5)


def test_stacked_adam_is_one_adam_per_member_and_skips_the_members_not_named():
    nets = [torch.nn.Linear(4, 3) for _ in range(3)]
    stacked = Stacked(nets, torch.device('cpu'), grad=True)
    opts = [torch.optim.Adam(n.parameters(), lr=1e-2) for n in nets]
    adam = StackedAdam(stacked, lr=1e-2)
    rng = np.random.default_rng(0)
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        mask = rng.random(3) < 0.7
        grads = [torch.randn(p.shape, generator=g) for p in stacked.params.values()]
        before = [p.detach().clone() for p in stacked.params.values()]
        idx = np.flatnonzero(mask).tolist()
        adam.step_rows([gr[idx] for gr in grads], idx)
        for i in range(3):
            if mask[i]:
                for p, gr in zip(nets[i].parameters(), grads, strict=True):
                    p.grad = stack_layout(gr[i]).clone()
                opts[i].step()
            else:
                for p, old in zip(stacked.params.values(), before, strict=True):
                    assert torch.equal(p[i], old[i])
    for i in range(3):
        for name, p in nets[i].named_parameters():
            assert torch.allclose(stacked.member(i)[name], p, rtol=0, atol=1e-6)
        assert adam.steps[i] == opts[i].state[nets[i].weight]['step']


@pytest.mark.parametrize('algorithm', ['t_ddpg', 't_maml_ddpg'])
def test_population_draws_the_task_episodes_the_single_trainer_draws(tmp_path, algorithm):
    cfg = tiny(algorithm, train_tasks=6, episodes=4, **(MAML if algorithm == 't_maml_ddpg'
                                                       else {}))
    single = Trainer(cfg, tmp_path / 'single', tensorboard=False)
    single.train(progress=False)
    run(cfg, [0], tmp_path)
    seeds = [r[2] for r in rows(tmp_path / 's0' / 'progress.csv')[1:]]   # the seed column
    assert seeds == [r[2] for r in rows(tmp_path / 'single' / 'progress.csv')[1:]]
    assert len(set(seeds)) == 4 and all(int(s) > 10**12 for s in seeds)


def test_population_refuses_what_it_cannot_run(tmp_path):
    with pytest.raises(ValueError, match='distinct seeds'):
        PopulationTrainer(tiny('t_ddpg'), [0, 0], [tmp_path / 'a', tmp_path / 'b'])
    run(tiny('t_ddpg', episodes=4), [0], tmp_path)
    with pytest.raises(ValueError, match='no train_state'):
        PopulationTrainer(tiny('t_ddpg', episodes=4), [0, 1], [tmp_path / 's0', tmp_path / 'x'])
    with pytest.raises(ValueError, match='set train_tasks'):
        PopulationTrainer(tiny('t_maml_ddpg', maml={'adaptation': 'task_critic'}), [0],
                          [tmp_path / 'tc'])


def test_train_cli_trains_a_population_into_one_folder_per_seed(tmp_path, capsys):
    from tmaml_planner.cli.train import main
    argv = ['--algorithm', 't_ddpg', '--episodes', '4', '--warmup-steps', '300',
            '--parallel-episodes', '2', '--test-bank-size', '1', '--updates-per-step', '0.05',
            '--ddpg.hidden', '16', '16', '--seeds', '3', '4', '--out', str(tmp_path),
            '--no-progress', '--no-tensorboard']
    assert main(argv) == 0
    out = capsys.readouterr().out
    for s in (3, 4):
        assert f'seed {s}: 4 episodes' in out
        policy = ActorPolicy(tmp_path / f's{s}' / 'policy.pt')
        assert policy.metadata['seed'] == s
        assert (tmp_path / f's{s}' / 'train_state.pt').exists()
    assert main([*argv, '--policy-out', str(tmp_path / 'p.pt')]) == 2


def _kill_after_first_checkpoint(cfg_path: Path, out: Path) -> None:
    """Run `train --seeds 0 1` in a subprocess and SIGKILL it once both members saved."""
    import os
    import signal
    import subprocess
    import sys
    import time
    env = {**os.environ, 'PYTHONUNBUFFERED': '1'}
    proc = subprocess.Popen([sys.executable, '-m', 'tmaml_planner.cli.train', '--config',
                             str(cfg_path), '--seeds', '0', '1', '--out', str(out),
                             '--no-progress', '--no-tensorboard'], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while not all((out / f's{s}' / 'train_state.pt').exists() for s in (0, 1)):
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ''
            assert time.monotonic() < deadline, 'no checkpoint within 120 s'
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()


def test_population_resumes_after_a_kill(tmp_path):
    """SIGKILL after the first checkpoint; the resumed run is the uninterrupted one."""
    import yaml
    cfg = tiny('t_ddpg')
    cfg_path = tmp_path / 'cfg.yaml'
    cfg_path.write_text(yaml.safe_dump({**TINY, 'algorithm': 't_ddpg'}))
    _kill_after_first_checkpoint(cfg_path, tmp_path / 'run')
    assert not (tmp_path / 'run' / 's0' / 'policy.pt').exists(), 'finished before the kill'
    resumed = PopulationTrainer(cfg, [0, 1], [tmp_path / 'run' / f's{s}' for s in (0, 1)])
    assert resumed.resumed and 0 < resumed.episodes < cfg.episodes
    resumed.train(progress=False)
    ref = run(cfg, [0, 1], tmp_path / 'ref')
    for i in range(2):
        assert close(member(ref, i), member(resumed, i)) <= TOL
        for name in ('progress.csv', 'tests.csv'):
            assert rows(tmp_path / 'ref' / f's{i}' / name) == \
                rows(tmp_path / 'run' / f's{i}' / name)


@pytest.mark.parametrize('phase', ['writing', 'renaming'])
def test_a_save_killed_midway_leaves_the_members_at_one_episode(tmp_path, monkeypatch,
                                                                 phase):
    """A kill while the states are written (or renamed) resumes at the old (new) episode."""
    import tmaml_planner.learning.population as population
    cfg = tiny('t_ddpg', episodes=8)
    ref = run(cfg, [0, 1, 2], tmp_path / 'ref')
    dirs = [tmp_path / 'run' / f's{s}' for s in (0, 1, 2)]
    pop = PopulationTrainer(cfg, [0, 1, 2], dirs)
    pop.train(progress=False, stop_after=4)         # saved at 4 (checkpoint_every)
    calls = {'n': 0}

    class Killed(BaseException):
        pass

    if phase == 'writing':
        real = population.save_checkpoint

        def dying(*a, **kw):
            calls['n'] += 1
            if calls['n'] == 2:
                raise Killed
            return real(*a, **kw)
        monkeypatch.setattr(population, 'save_checkpoint', dying)
    else:
        real_replace = Path.replace

        def dying_replace(self, target):
            if self.name == 'train_state.next.pt':
                calls['n'] += 1
                if calls['n'] == 2:
                    raise Killed
            return real_replace(self, target)
        monkeypatch.setattr(Path, 'replace', dying_replace)
    with pytest.raises(Killed):
        pop.train(progress=False)                   # the next save, at 8, dies midway
    monkeypatch.undo()
    resumed = PopulationTrainer(cfg, [0, 1, 2], dirs)
    assert resumed.episodes == (4 if phase == 'writing' else 8)
    assert not any((d / 'train_state.next.pt').exists() for d in dirs)
    resumed.train(progress=False)
    for i in range(3):
        assert close(member(ref, i), member(resumed, i)) <= TOL
        assert rows(tmp_path / 'ref' / f's{i}' / 'progress.csv') == \
            rows(dirs[i] / 'progress.csv')
