"""Training runs: determinism, kill-and-resume, config handling, the policy checkpoint."""

import csv
import os
import signal
import subprocess
import sys
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tmaml_planner.cli.train import main as train_main
from tmaml_planner.learning.agents import MetaIteration
from tmaml_planner.learning.sim_training import TrainConfig, Trainer, config_from_dict
from tmaml_planner.policies import ActorPolicy
from tmaml_planner.rollout import training_seed

ROOT = Path(__file__).resolve().parents[1]
TINY = {'episodes': 12, 'warmup_steps': 300, 'eval_every': 6, 'test_bank_size': 2,
        'checkpoint_every': 4, 'parallel_episodes': 2, 'replay_size': 20_000,
        'updates_per_step': 0.05,
        'ddpg': {'hidden': [32, 32], 'batch_size': 32},
        'maml': {'tasks_per_meta_update': 2, 'task_states': 16}}


def tiny(algorithm: str, **kw) -> TrainConfig:
    return config_from_dict({**TINY, 'algorithm': algorithm, **kw})


def actor_params(trainer: Trainer) -> list[torch.Tensor]:
    return [p.detach().clone() for p in trainer.agent.actor.parameters()]


def rows(path: Path, drop: str = 'wall_time_s') -> list[list[str]]:
    with path.open() as f:
        r = list(csv.reader(f))
    i = r[0].index(drop)
    return [row[:i] + row[i + 1:] for row in r]


@pytest.mark.parametrize('algorithm', ['t_ddpg', 't_maml_ddpg'])
def test_fixed_seed_reproduces_a_short_training_run_exactly(tmp_path, algorithm):
    runs = []
    for name in ('a', 'b'):
        tr = Trainer(tiny(algorithm), tmp_path / name, tensorboard=False)
        tr.train(progress=False)
        runs.append((actor_params(tr), rows(tmp_path / name / 'progress.csv'),
                     rows(tmp_path / name / 'tests.csv')))
    (pa, ca, ta), (pb, cb, tb) = runs
    assert all(torch.equal(x, y) for x, y in zip(pa, pb, strict=True))
    assert ca == cb and ta == tb
    assert len(ca) == 1 + 12 and len(ta) == 1 + 3     # header, episodes; tests at 0, 6, 12
    other = Trainer(tiny(algorithm, seed=1), tmp_path / 'c', tensorboard=False)
    other.train(progress=False)
    assert not all(torch.equal(x, y) for x, y in zip(pa, actor_params(other), strict=True))


def test_maml_counts_support_and_query_episodes_and_matches_actor_updates(tmp_path):
    tr = Trainer(tiny('t_maml_ddpg'), tmp_path, tensorboard=False)
    state = tr.train(progress=False)
    assert state.episodes == 12
    assert tr.agent.updates > 0
    assert tr.agent.actor_updates == tr.agent.updates     # matched-update variant
    unmatched = Trainer(tiny('t_maml_ddpg', maml={**TINY['maml'], 'matched_updates': False}),
                        tmp_path / 'u', tensorboard=False)
    unmatched.train(progress=False)
    assert 0 < unmatched.agent.actor_updates < unmatched.agent.updates


def _hand_written_meta_iteration(tr: Trainer, queue: deque) -> None:
    """Run the online T-MAML-DDPG iteration with its schedule written out (the reference)."""
    cfg, agent, rng = tr.cfg, tr.agent, tr.rng

    def draw(states):
        return torch.from_numpy(states[rng.integers(0, len(states), size=cfg.maml.task_states)])

    seeds = [training_seed(cfg.seed, tr.state.episodes + 2 * t) for t in range(2)]
    supports = tr._collect(seeds)
    s_states = [draw(ep.states) for ep in supports]
    adapted = [agent.adapted_actor(s) for s in s_states]
    queries = tr._collect(seeds, actors=adapted)
    tasks = [(s, draw(q.states)) for s, q in zip(s_states, queries, strict=True)]
    n = tr._updates_for(sum(e.steps for e in supports + queries))
    if n:
        for _ in range(n):
            agent.update(tr.replay.sample(cfg.ddpg.batch_size), update_actor=False)
        agent.meta_update(tasks)
        queue.extend(tasks)
        for _ in range(n - 1):
            pick = rng.choice(len(queue), size=min(2, len(queue)), replace=False)
            agent.meta_update([queue[int(i)] for i in pick])
    tr.state.episodes += 4


def test_online_meta_iteration_is_the_hand_written_schedule(tmp_path):
    cfg = tiny('t_maml_ddpg', episodes=16)
    tr = Trainer(cfg, tmp_path / 'meta', tensorboard=False)
    assert isinstance(tr.meta, MetaIteration) and tr.meta.rng is tr.rng
    ref = Trainer(cfg, tmp_path / 'ref', tensorboard=False)
    queue: deque = deque(maxlen=4 * cfg.maml.tasks_per_meta_update)
    for _ in range(4):
        tr.state.episodes += len(tr._iteration())
        _hand_written_meta_iteration(ref, queue)
    assert tr.agent.meta_updates == ref.agent.meta_updates > 0
    for net in ('actor', 'critic', 'actor_target', 'critic_target'):
        for a, b in zip(getattr(tr.agent, net).parameters(), getattr(ref.agent, net).parameters(),
                        strict=True):
            assert torch.equal(a, b), net
    assert Trainer(tiny('t_ddpg'), tmp_path / 'td', tensorboard=False).meta is None


def test_resume_after_stop_continues_the_same_run(tmp_path):
    ref = Trainer(tiny('t_ddpg'), tmp_path / 'ref', tensorboard=False)
    ref.train(progress=False)
    part = Trainer(tiny('t_ddpg'), tmp_path / 'run', tensorboard=False)
    part.train(progress=False, stop_after=6)        # checkpoint at 4, then stops at 6
    resumed = Trainer(tiny('t_ddpg'), tmp_path / 'run', tensorboard=False)
    assert resumed.resumed and resumed.state.episodes == 6
    resumed.train(progress=False)
    assert all(torch.equal(x, y) for x, y in zip(actor_params(ref), actor_params(resumed),
                                                strict=True))
    assert rows(tmp_path / 'ref' / 'progress.csv') == rows(tmp_path / 'run' / 'progress.csv')


def test_killed_training_process_resumes_from_its_last_checkpoint(tmp_path):
    out = tmp_path / 'killed'
    cfg_file = tmp_path / 'cfg.yaml'
    import yaml
    cfg_file.write_text(yaml.safe_dump({**TINY, 'episodes': 40, 'checkpoint_every': 2}))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT / 'ros2_ws' / 'src' / p) for p in ('intersection_sim', 'tmaml_planner')]))
    cmd = [sys.executable, '-m', 'tmaml_planner.cli.train', '--algorithm', 't_ddpg',
           '--config', str(cfg_file), '--out', str(out), '--no-progress', '--no-tensorboard']
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / 'train_state.pt').exists() and len(rows(out / 'progress.csv')) > 7:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stdout.read().decode()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(rows(out / 'progress.csv')) - 1
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert 'resuming' in res.stdout
    at = int(res.stdout.split('at episode ')[1].split()[0])
    assert at >= 2 and done_before - at < 2 + 2           # lost at most one interval (+1 batch)
    progress = rows(out / 'progress.csv')
    assert [int(r[0]) for r in progress[1:]] == list(range(1, 41))
    policy = ActorPolicy(out / 'policy.pt')
    assert policy.k == 4 and policy.metadata['episodes'] == 40


def test_bad_config_is_reported_with_the_known_keys(capsys, tmp_path):
    assert train_main(['--no_such_key', '1']) == 2
    assert 'no_such_key' in capsys.readouterr().err
    assert train_main(['--episode', '1']) == 2          # a near miss: the flag meant is named
    assert '--episodes' in capsys.readouterr().err
    bad = tmp_path / 'bad.yaml'
    bad.write_text('no_such_key: 1\n')
    assert train_main(['--config', str(bad)]) == 2
    err = capsys.readouterr().err
    assert 'no_such_key' in err and 'episodes' in err
    with pytest.raises(ValueError, match='algorithm'):
        TrainConfig(algorithm='ppo')


def test_resuming_with_another_config_is_refused(tmp_path):
    tr = Trainer(tiny('t_ddpg'), tmp_path, tensorboard=False)
    tr.train(progress=False, stop_after=4)
    with pytest.raises(ValueError, match='another config'):
        Trainer(tiny('t_ddpg', seed=3), tmp_path, tensorboard=False)


def test_a_checkpoint_older_than_a_config_field_still_resumes(tmp_path):
    """A field added since (flush_denormal) matches when the run keeps its default."""
    from tmaml_planner.checkpoint import load_checkpoint, save_checkpoint
    from tmaml_planner.learning.sim_training import config_matches
    tr = Trainer(tiny('t_ddpg'), tmp_path, tensorboard=False)
    tr.train(progress=False, stop_after=4)
    data = load_checkpoint(tr.state_path)
    meta = dict(data.pop('metadata'))
    meta['train_config'] = {k: v for k, v in meta['train_config'].items()
                            if k != 'flush_denormal'}
    # A nested field added since (ddpg.td3) as well.
    meta['train_config']['ddpg'] = {k: v for k, v in meta['train_config']['ddpg'].items()
                                    if k != 'td3'}
    save_checkpoint(tr.state_path, meta, data)
    assert Trainer(tiny('t_ddpg'), tmp_path, tensorboard=False).resumed
    assert not config_matches(meta['train_config'], tiny('t_ddpg', flush_denormal=True))
    td3 = tiny('t_ddpg')
    td3 = replace(td3, ddpg=replace(td3.ddpg, td3=True))
    assert not config_matches(meta['train_config'], td3)
    assert not config_matches({**meta['train_config'], 'gone': 1}, tiny('t_ddpg'))
    assert not config_matches(None, tiny('t_ddpg'))
    with pytest.raises(ValueError, match='another config'):
        Trainer(tiny('t_ddpg', flush_denormal=True), tmp_path, tensorboard=False)


def test_outs_must_name_one_folder_per_seed(tmp_path, capsys):
    assert train_main(['--seeds', '0', '1', '--outs', str(tmp_path / 'a')]) == 2
    assert 'one per seed' in capsys.readouterr().err
    assert train_main(['--outs', str(tmp_path / 'a')]) == 2
    assert '--outs goes with --seeds' in capsys.readouterr().err


def test_reward_scale_scales_the_replay_only_and_product_reward_is_trained_on(tmp_path):
    """Warm-up episodes are the same; the replay holds scaled rewards; logs stay unscaled."""
    from intersection_sim.reward import PRODUCT_REWARD
    warm = {'episodes': 2, 'warmup_steps': 10_000, 'eval_every': 2}
    one = Trainer(tiny('t_ddpg', **warm), tmp_path / 'one', tensorboard=False)
    half = Trainer(tiny('t_ddpg', reward_scale=0.5, **warm), tmp_path / 'half',
                   tensorboard=False)
    one.train(progress=False)
    half.train(progress=False)
    n = one.replay.size
    assert n == half.replay.size > 0
    assert np.array_equal(half.replay.reward[:n], one.replay.reward[:n] * np.float32(0.5))
    assert (tmp_path / 'one' / 'progress.csv').read_text().splitlines()[1].split(',')[6] == \
        (tmp_path / 'half' / 'progress.csv').read_text().splitlines()[1].split(',')[6]
    product = Trainer(tiny('t_ddpg', reward='product', **warm), tmp_path / 'product',
                      tensorboard=False)
    assert product.sim_config is not None and product.sim_config.reward == PRODUCT_REWARD
    product.train(progress=False)
    # The same random driving, another reward: the time cost is in every step's reward.
    assert np.array_equal(product.replay.action[:n], one.replay.action[:n])
    assert not np.array_equal(product.replay.reward[:n], one.replay.reward[:n])
    assert float(product.replay.reward[:n].max()) <= -0.1 + 1e-6
    with pytest.raises(ValueError, match=r"reward must be one of \['paper', 'product', "
                       r"'product_discounted'\], got 'fast'"):
        tiny('t_ddpg', reward='fast')
    with pytest.raises(ValueError, match='reward_scale must be a positive number'):
        tiny('t_ddpg', reward_scale=0.0)


def test_action_repeat_holds_the_actions_and_keeps_one_transition_per_decision(tmp_path):
    """Each decision is held 3 steps; the replay keeps one transition per decision."""
    import csv
    import math
    warm = {'episodes': 4, 'warmup_steps': 10_000, 'eval_every': 4}
    held = Trainer(tiny('t_ddpg', action_repeat=3, **warm), tmp_path / 'held',
                   tensorboard=False)
    held.train(progress=False)
    with open(tmp_path / 'held' / 'progress.csv') as f:
        steps = [int(r['steps']) for r in csv.DictReader(f)]
    assert held.state.env_steps == sum(steps)          # counted in decision periods
    assert held.replay.size == sum(math.ceil(n / 3) for n in steps)
    # The warm-up's uniform-random actions, one per decision: no two decisions equal.
    a = held.replay.action[:held.replay.size]
    assert len(np.unique(a)) == len(a)
    # Correlated exploration is drawn once per decision: its correlation time stays 2 s.
    from tmaml_planner.learning.agents import Exploration
    from tmaml_planner.learning.population import PopulationTrainer
    cfg = tiny('t_ddpg', action_repeat=3, ddpg={**TINY['ddpg'],
                                                'exploration_correlation_s': 2.0})
    assert Trainer(cfg, tmp_path / 'ou', tensorboard=False)._dt == pytest.approx(0.3)
    pop = PopulationTrainer(cfg, [0], [tmp_path / 'pop'])
    assert pop._exploration()[0].c == pytest.approx(Exploration.of(cfg.ddpg, 0.3).c)
    assert Exploration.of(cfg.ddpg, 0.3).c != pytest.approx(Exploration.of(cfg.ddpg, 0.1).c)
    for bad in (0, 51):
        with pytest.raises(ValueError, match=r'action_repeat must be a whole number of '
                           r'decision periods in \[1, 50\]'):
            tiny('t_ddpg', action_repeat=bad)


def test_a_stable_slot_policy_is_deployed_with_the_states_it_was_trained_on(tmp_path):
    """stable_slots goes into the policy checkpoint; the planner and the evaluation use it."""
    from tmaml_planner.evaluation import evaluate
    from tmaml_planner.planner_core import PlannerCore
    from tmaml_planner.rollout import TEST_BANK_SEED
    tr = Trainer(tiny('t_ddpg', episodes=4, stable_slots=True), tmp_path, tensorboard=False)
    tr.train(progress=False)
    path = tr.save_policy(tmp_path / 'policy.pt')
    policy = ActorPolicy(path)
    assert policy.stable_slots and policy.metadata['stable_slots'] is True
    assert PlannerCore(policy).buffer.stable_slots
    seeds = [TEST_BANK_SEED + i for i in range(4)]
    mine = [(e.outcome, e.steps, e.episode_return) for e in tr.evaluate(seeds)]
    assert [(e.outcome, e.steps, e.episode_return) for e in evaluate(str(path), seeds)] == mine
    # A checkpoint from before the option (no key) stacks per frame.
    plain = Trainer(tiny('t_ddpg', episodes=4), tmp_path / 'plain', tensorboard=False)
    assert not ActorPolicy(plain.save_policy(tmp_path / 'plain.pt')).stable_slots


def test_yield_share_is_the_training_traffic(tmp_path):
    from intersection_sim.engine import SimConfig
    from tmaml_planner.learning.sim_training import training_sim_config
    cfg = tiny('t_ddpg', yield_share=[0.0, 0.5], reward='product')
    assert cfg.yield_share == (0.0, 0.5)
    sim = training_sim_config(cfg, None)
    assert sim.scenario.yield_share == (0.0, 0.5) and sim.reward.time_cost > 0
    assert training_sim_config(tiny('t_ddpg'), None) is None
    base = SimConfig(substeps=3)
    assert training_sim_config(cfg, base).substeps == 3
    tr = Trainer(cfg, tmp_path, tensorboard=False)
    assert tr.sim_config is not None and tr.sim_config.scenario.yield_share == (0.0, 0.5)


def test_rule_warmup_drives_the_warmup_episodes_with_the_rule(tmp_path):
    """Without noise the warm-up episodes are the rule's own; with it, near them."""
    from intersection_sim.state import Outcome
    from tmaml_planner.evaluation import evaluate
    warm = {'episodes': 4, 'warmup_steps': 10_000, 'eval_every': 4}

    def episodes(name: str, **kw) -> list[tuple[int, int, int, float]]:
        Trainer(tiny('t_ddpg', **warm, **kw), tmp_path / name,
                tensorboard=False).train(progress=False)
        with (tmp_path / name / 'progress.csv').open() as f:
            return [(int(r['seed']), int(r['outcome']), int(r['steps']), float(r['return']))
                    for r in csv.DictReader(f)]
    exact = episodes('exact', warmup_policy='rule_tuned',
                     ddpg={**TINY['ddpg'], 'exploration_noise': 0.0})
    rule = evaluate('rule_tuned', [seed for seed, *_ in exact])
    assert [(o, n) for _, o, n, _ in exact] == [(int(e.outcome), e.steps) for e in rule]
    assert [r for *_, r in exact] == pytest.approx([e.episode_return for e in rule], abs=1e-3)
    noisy = episodes('noisy', warmup_policy='rule_tuned')
    uniform = episodes('uniform')
    assert [e[0] for e in noisy] == [e[0] for e in exact] == [e[0] for e in uniform]
    assert noisy != exact
    # The rule's driving passes where uniform-random driving does not.
    passed = int(Outcome.PASSED)
    assert sum(o == passed for _, o, *_ in noisy) > sum(o == passed for _, o, *_ in uniform)
    with pytest.raises(ValueError, match='warmup_policy must be one of'):
        tiny('t_ddpg', warmup_policy='expert')
    with pytest.raises(ValueError, match='set train_gate too'):
        tiny('t_ddpg', warmup_policy='always_go')
    # Trained behind the gate: the episodes are the gated rule's, and the test curve is
    # gated too (an actor that always rushes is vetoed there).
    from tmaml_planner.evaluation import run_banked
    from tmaml_planner.rollout import always_go
    from tmaml_planner.safety_gate import SafetyGate
    gated = episodes('gated', warmup_policy='rule_tuned', train_gate=True,
                     ddpg={**TINY['ddpg'], 'exploration_noise': 0.0})
    rule = evaluate('rule_tuned', [seed for seed, *_ in gated], gate=SafetyGate())
    assert [(o, n) for _, o, n, _ in gated] == [(int(e.outcome), e.steps) for e in rule]
    assert [r for *_, r in gated] == pytest.approx([e.episode_return for e in rule], abs=1e-3)
    # Always-go demonstrations: full acceleration proposed, the gated rusher's episodes
    # (scripts/tune_gate.py); the replay keeps the proposals.
    rush = episodes('always_go', warmup_policy='always_go', train_gate=True,
                    ddpg={**TINY['ddpg'], 'exploration_noise': 0.0})
    seeds = [seed for seed, *_ in rush]
    rusher = run_banked(seeds, lambda n: always_go, 1, None, 64, SafetyGate())
    assert [(o, n) for _, o, n, _ in rush] == [(int(e.outcome), e.steps) for e in rusher]
    assert [r for *_, r in rush] == pytest.approx([e.episode_return for e in rusher],
                                                  abs=1e-3)
    assert [(o, n) for _, o, n, _ in rush] != [(o, n) for _, o, n, _ in gated]
    for gate, name in ((True, 'rush_gated'), (False, 'rush')):
        tr = Trainer(tiny('t_ddpg', **warm, train_gate=gate), tmp_path / name,
                     tensorboard=False)
        tr.agent.act = lambda states: np.full(len(states), 3.0)
        vetoes = sum(e.vetoes for e in tr.evaluate(list(range(700_000, 700_010))))
        assert vetoes > 0 if gate else vetoes == 0
