"""BagTrainer, TrainingSession and BagWatcher: learning from bags without a simulator.

Bags are recorded in-process (``exploration_bags``); the node and the flywheel are tested in
``test_trainer_node.py`` and ``test_flywheel.py``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip('rclpy')
pytest.importorskip('tmaml_msgs')

from exploration_bags import (  # noqa: E402
    OUExplorer,
    empty_bag,
    foreign_bag,
    record_exploration_bag,
    unfinished_bag,
)

from intersection_sim.bags import BagError  # noqa: E402
from tmaml_planner.checkpoint import (  # noqa: E402
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from tmaml_planner.features import FRAME_LAYOUT_VERSION  # noqa: E402
from tmaml_planner.learning.agents import DDPGConfig, MAMLConfig, MetaIteration  # noqa: E402
from tmaml_planner.learning.bag_training import (  # noqa: E402
    BAG_STATE_KIND,
    BagTrainer,
    BagWatcher,
    TrainingSession,
    load_train_config,
    state_path_for,
)
from tmaml_planner.learning.sim_training import TrainConfig  # noqa: E402
from tmaml_planner.policies import CHECKPOINT_DIR, ActorPolicy, make_policy  # noqa: E402
from tmaml_planner.recorded.episodes import load_episodes, transitions_of  # noqa: E402
from tmaml_planner.recorded.transitions import RecordingError  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]

# Small networks and batches: these tests check behaviour, not learning.
SMALL = DDPGConfig(hidden=(32, 32), batch_size=32)


def config(algorithm: str = 't_ddpg', seed: int = 0, **kw) -> TrainConfig:
    """Return a small training config."""
    return TrainConfig(algorithm=algorithm, seed=seed, ddpg=kw.pop('ddpg', SMALL), **kw)


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two small exploration bags (3 and 2 episodes)."""
    root = tmp_path_factory.mktemp('bag_training')
    explorer = OUExplorer()
    record_exploration_bag(root / 'a', [100, 101, 102], explorer, noise_seed=1)
    record_exploration_bag(root / 'b', [200, 201], explorer, noise_seed=2)
    return {'a': root / 'a', 'b': root / 'b'}


def weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Return a detached copy of the parameters."""
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    """Whether two state dicts are equal bit for bit."""
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# -- data --------------------------------------------------------------------------------------
def test_replay_holds_the_bags_transitions_and_grows_with_new_bags(bags) -> None:
    trainer = BagTrainer(config())
    first = trainer.add_bag(bags['a'])
    expected = transitions_of(load_episodes([bags['a']]), 4)
    assert (first.episodes, first.transitions) == (3, len(expected))
    n = trainer.replay.size
    np.testing.assert_array_equal(trainer.replay.state[:n], expected.states)
    np.testing.assert_array_equal(trainer.replay.action[:n, 0], expected.actions)
    np.testing.assert_array_equal(trainer.replay.reward[:n, 0], expected.rewards)
    trainer.train(5)
    second, again = trainer.add_bags([bags['b'], bags['a']])
    assert second.ok and second.episodes == 2
    assert again.duplicate and not again.ok
    assert trainer.replay.size == n + second.transitions == trainer.transitions
    assert trainer.bags == [str(bags['a']), str(bags['b'])]
    assert trainer.episodes == 5


def test_bad_bags_raise_clear_errors_and_add_bags_reports_them(bags, tmp_path) -> None:
    empty = empty_bag(tmp_path / 'empty')
    chatter = foreign_bag(tmp_path / 'chatter')
    partial = unfinished_bag(tmp_path / 'partial')
    (tmp_path / 'not_a_bag').mkdir()
    trainer = BagTrainer(config())
    with pytest.raises(BagError, match='empty bag'):
        trainer.add_bag(empty)
    with pytest.raises(BagError, match=r'none of our topics.*/chatter \(std_msgs/msg/String'):
        trainer.add_bag(chatter)
    with pytest.raises(RecordingError, match='no complete episode.*no end in the bag'):
        trainer.add_bag(partial)
    with pytest.raises(RecordingError, match='no transitions'):
        trainer.train(1)
    reports = trainer.add_bags([empty, tmp_path / 'not_a_bag', chatter, partial, bags['b'],
                                tmp_path / 'missing'])
    assert [r.ok for r in reports] == [False, False, False, False, True, False]
    assert 'empty bag' in reports[0].error
    assert 'not a rosbag2 MCAP bag' in reports[1].error
    assert 'none of our topics' in reports[2].error
    assert 'no complete episode' in reports[3].error
    assert 'no such bag' in reports[5].error
    assert trainer.bags == [str(bags['b'])]
    trainer.train(3)


# -- learning ----------------------------------------------------------------------------------
@pytest.mark.parametrize('algorithm', ['ddpg', 't_ddpg', 't_maml_ddpg'])
def test_training_is_deterministic_for_a_seed(bags, algorithm) -> None:
    def run(seed: int) -> tuple[dict, dict, dict]:
        trainer = BagTrainer(config(algorithm, seed))
        trainer.add_bags([bags['a'], bags['b']])
        losses = trainer.train(30)
        return weights(trainer.agent.actor), weights(trainer.agent.critic), losses

    a, b, c = run(0), run(0), run(1)
    assert same(a[0], b[0]) and same(a[1], b[1]) and a[2] == b[2]
    assert not same(a[0], c[0])
    assert set(a[2]) == ({'critic_loss', 'meta_loss'} if algorithm == 't_maml_ddpg'
                         else {'critic_loss', 'actor_loss'})


def test_maml_meta_updates_are_drawn_from_recorded_episodes(bags) -> None:
    trainer = BagTrainer(config('t_maml_ddpg'))
    trainer.add_bag(bags['a'])
    assert [len(s) for s in trainer._task_episodes] == _episode_steps(bags['a'])
    support, query = trainer._task()
    m = trainer.cfg.maml.task_states
    assert support.shape == query.shape == (m, trainer.agent.state_dim)
    # Support and query of a task come from one episode, from disjoint steps.
    owner = [next(i for i, s in enumerate(trainer._task_episodes)
                  if (s == row.numpy()).all(axis=1).any()) for row in torch.cat([support, query])]
    assert len(set(owner)) == 1
    states = trainer._task_episodes[owner[0]]

    def steps_of(rows: torch.Tensor) -> set[int]:
        # Steps of the rows that occur once in the episode (a stopped ego with no traffic
        # left repeats its state).
        hits = [np.flatnonzero((states == r.numpy()).all(axis=1)) for r in rows]
        return {int(h[0]) for h in hits if len(h) == 1}

    assert steps_of(support) and steps_of(query)
    assert not steps_of(support) & steps_of(query)
    trainer.train(20)
    assert trainer.agent.meta_updates == trainer.agent.actor_updates == 20   # matched

    unmatched = BagTrainer(config('t_maml_ddpg', maml=MAMLConfig(matched_updates=False)))
    unmatched.add_bag(bags['a'])
    period = unmatched._meta_period()
    mean_steps = unmatched.transitions / unmatched.episodes
    assert period == round(2 * 2 * mean_steps * 0.25) > 1
    unmatched.train(2 * period + 1)
    assert unmatched.agent.meta_updates == 2


@pytest.mark.parametrize('matched', [True, False])
def test_bag_meta_iteration_is_the_hand_written_schedule(bags, matched) -> None:
    # The bag trainer drives the online trainer's MetaIteration; the reference is its
    # schedule written out: a critic step per update, a meta-update on fresh tasks of
    # recorded episodes whenever the critic updates reach a multiple of the period.
    maml = MAMLConfig(matched_updates=matched, task_states=16)
    cfg = config('t_maml_ddpg', maml=maml, updates_per_step=0.02)
    trainer, ref = BagTrainer(cfg), BagTrainer(cfg)
    assert isinstance(trainer.meta, MetaIteration) and trainer.meta.rng is trainer.rng
    for t in (trainer, ref):
        t.add_bags([bags['a'], bags['b']])
    period = trainer._meta_period()
    assert period == (1 if matched else round(2 * 2 * ref.transitions / ref.episodes * 0.02))

    def task() -> tuple[torch.Tensor, torch.Tensor]:
        states = ref._task_episodes[int(ref.rng.integers(len(ref._task_episodes)))]
        n = len(states)
        order = ref.rng.permutation(n)
        support_pool, query_pool = order[:max(n // 2, 1)], order[max(n // 2, 1):]
        return (torch.from_numpy(states[ref.rng.choice(support_pool, size=16)]),
                torch.from_numpy(states[ref.rng.choice(query_pool, size=16)]))

    for updates in (5, 13):
        trainer.train(updates)
        for _ in range(updates):
            ref.agent.update(ref.replay.sample(32), update_actor=False)
            if ref.agent.updates % period == 0:
                ref.agent.meta_update([task(), task()])
    assert trainer.agent.meta_updates == ref.agent.meta_updates == 18 // period
    assert same(weights(trainer.agent.actor), weights(ref.agent.actor))
    assert same(weights(trainer.agent.critic), weights(ref.agent.critic))
    assert BagTrainer(config('t_ddpg')).meta is None


def _episode_steps(bag: Path) -> list[int]:
    return [len(e.states) - 1 for e in load_episodes([bag]).episodes]


def test_bc_alpha_pulls_the_actor_to_the_recorded_actions(tmp_path) -> None:
    steady = OUExplorer(sigma=0.0, theta=1.0, mean=1.0)     # always 1.0 m/s^2
    bag = tmp_path / 'steady'
    record_exploration_bag(bag, [300, 301], steady, noise_seed=0)
    trainer = BagTrainer(config(ddpg=DDPGConfig(hidden=(32, 32), batch_size=64,
                                                actor_lr=3e-3)), bc_alpha=1e-4)
    trainer.add_bag(bag)
    trainer.train(300)
    states = torch.from_numpy(trainer.replay.state[:trainer.replay.size])
    with torch.no_grad():
        actions = trainer.agent.actor(states).numpy()
    assert abs(float(actions.mean()) - 1.0) < 0.2, float(actions.mean())
    with pytest.raises(ValueError, match='ddpg and t_ddpg only'):
        BagTrainer(config('t_maml_ddpg'), bc_alpha=1.0)


# -- checkpoints -------------------------------------------------------------------------------
def test_policy_checkpoint_is_what_the_planner_loads(bags, tmp_path) -> None:
    trainer = BagTrainer(config())
    trainer.add_bags([bags['a'], bags['b']])
    trainer.train(12)
    path = trainer.save_policy(tmp_path / 'out' / 'policy.pt')
    assert not [p for p in path.parent.iterdir() if p.name != 'policy.pt'], 'temp file left'
    meta = load_checkpoint(path)['metadata']
    assert meta['algorithm'] == 't_ddpg' and meta['k'] == 4
    assert meta['frame_layout_version'] == FRAME_LAYOUT_VERSION
    assert meta['bags'] == [str(bags['a']), str(bags['b'])]
    assert meta['updates'] == 12 and meta['episodes'] == 5 and meta['kind'] == 'policy'
    assert meta['source'] == 'bags' and meta['seed'] == 0
    policy = make_policy(str(path))
    assert isinstance(policy, ActorPolicy)
    assert policy.name == 't_ddpg_bags_u12' and policy.k == 4
    assert same(weights(policy.actor), weights(trainer.agent.actor))


def test_resume_from_the_trainer_state_equals_an_uninterrupted_run(bags, tmp_path) -> None:
    cfg = config('t_maml_ddpg')
    whole = BagTrainer(cfg)
    whole.add_bag(bags['a'])
    whole.train(20)
    whole.add_bag(bags['b'])
    whole.train(20)

    first = BagTrainer(cfg)
    first.add_bag(bags['a'])
    first.train(20)
    first.add_bag(bags['b'])
    state = first.save_state(tmp_path / 'state.pt')
    assert load_checkpoint(state)['metadata']['kind'] == BAG_STATE_KIND
    resumed = BagTrainer(cfg, init=state)
    assert resumed.bags == first.bags and resumed.updates == 20
    assert all(r.ok for r in resumed.resume_reports)
    assert resumed.replay.size == first.replay.size
    resumed.train(20)
    assert same(weights(resumed.agent.actor), weights(whole.agent.actor))
    assert same(weights(resumed.agent.critic), weights(whole.agent.critic))


def test_init_from_a_policy_takes_its_actor(bags, tmp_path) -> None:
    donor = BagTrainer(config(seed=5))
    donor.add_bag(bags['a'])
    donor.train(10)
    path = donor.save_policy(tmp_path / 'donor.pt')
    trainer = BagTrainer(config(seed=0), init=path)
    assert same(weights(trainer.agent.actor), weights(donor.agent.actor))
    assert same(weights(trainer.agent.actor_target), weights(donor.agent.actor))
    fresh = BagTrainer(config(seed=0))
    assert same(weights(trainer.agent.critic), weights(fresh.agent.critic))


def test_init_from_the_online_trainers_state(bags, tmp_path) -> None:
    from tmaml_planner.learning.sim_training import Trainer

    cfg = config(seed=4)
    online = Trainer(cfg, tmp_path / 'online', tensorboard=False)
    online.save_state()
    trainer = BagTrainer(config(seed=0), init=online.state_path)
    for name in ('actor', 'critic', 'actor_target', 'critic_target'):
        assert same(weights(getattr(trainer.agent, name)), weights(getattr(online.agent, name)))
    assert trainer.bags == [] and trainer.init_path == str(online.state_path)


def test_checkpoints_of_another_k_frame_layout_or_network_are_refused(bags, tmp_path) -> None:
    # The shipped DDPG policy (k = 1, 128-128) given to a T-DDPG trainer (k = 4).
    with pytest.raises(CheckpointError) as err:
        BagTrainer(TrainConfig(algorithm='t_ddpg'), init=CHECKPOINT_DIR / 'ddpg.pt')
    text = str(err.value)
    assert 'does not match the bags' in text and "differs in ['k']" in text
    assert "'k': 1" in text and "'k': 4" in text

    trainer = BagTrainer(config())
    path = trainer.save_policy(tmp_path / 'p.pt')
    data = load_checkpoint(path)
    data['metadata']['frame_layout_version'] = FRAME_LAYOUT_VERSION + 1
    old = save_checkpoint(tmp_path / 'other_layout.pt', data['metadata'],
                          {'actor': data['actor']})
    with pytest.raises(CheckpointError) as err:
        BagTrainer(config(), init=old)
    text = str(err.value)
    assert 'frame layout' in text and "differs in ['frame_layout_version']" in text
    assert f"'frame_layout_version': {FRAME_LAYOUT_VERSION + 1}" in text
    assert f"'frame_layout_version': {FRAME_LAYOUT_VERSION}" in text

    with pytest.raises(CheckpointError, match=r"differs in \['hidden'\].*\[32, 32\].*\[64, 64\]"):
        BagTrainer(config(ddpg=DDPGConfig(hidden=(64, 64))), init=path)
    state = trainer.save_state(tmp_path / 'state.pt')
    with pytest.raises(CheckpointError, match='resumes a t_ddpg bag training'):
        BagTrainer(config('t_maml_ddpg'), init=state)
    with pytest.raises(CheckpointError, match='does not exist'):
        BagTrainer(config(), init=tmp_path / 'missing.pt')


# -- rounds, watching, config ------------------------------------------------------------------
def test_session_rounds_checkpoints_and_budget(bags, tmp_path) -> None:
    trainer = BagTrainer(config())
    out = tmp_path / 'policy.pt'
    session = TrainingSession(trainer, out, updates_per_bag=30, total_updates=50)
    assert session.state_path == state_path_for(out) == tmp_path / 'policy.state.pt'
    session.queue([empty_bag(tmp_path / 'empty'), bags['a']])
    events = session.step(20)
    assert [e['event'] for e in events] == ['bag_skipped', 'bag_added']
    assert 'empty bag' in events[0]['error'] and events[1]['episodes'] == 3
    assert session.round_left == 30
    kinds = [e['event'] for _ in range(2) for e in session.step(20)]
    assert kinds == ['progress', 'progress', 'checkpoint']
    assert make_policy(str(out)).name == 't_ddpg_bags_u30'
    assert load_checkpoint(session.state_path)['metadata']['updates'] == 30
    # The second bag gets what is left of total_updates.
    session.queue([bags['b'], bags['a']])
    events = session.step(100)
    assert [(e['event'], e['duplicate']) for e in events] == [('bag_added', False),
                                                              ('bag_skipped', True)]
    assert session.round_left == 20
    events = session.step(100)
    assert [e['event'] for e in events] == ['progress', 'checkpoint', 'budget_spent']
    assert session.budget_spent and session.idle and trainer.updates == 50
    shutil.copytree(bags['b'], tmp_path / 'late')
    session.queue([tmp_path / 'late'])
    events = session.step(100)
    assert [e['event'] for e in events] == ['bag_skipped']
    assert 'total_updates (50) reached' in events[0]['error']
    assert session.idle and trainer.updates == 50 and len(trainer.bags) == 2


def test_watcher_picks_up_complete_bags_once(bags, tmp_path) -> None:
    watch = tmp_path / 'watch'
    watcher = BagWatcher(watch)
    assert watcher.poll() == []                  # the folder does not exist yet
    watch.mkdir()
    growing = watch / 'growing'
    growing.mkdir()
    (growing / 'growing_0.mcap').write_bytes(b'x' * 10)
    assert watcher.poll() == []                  # no metadata.yaml: still recording
    shutil.copytree(bags['a'], watch / 'done')
    assert watcher.poll() == []                  # first sight: wait one poll
    (growing / 'metadata.yaml').write_text('x')
    assert watcher.poll() == [watch / 'done']
    with (growing / 'growing_0.mcap').open('ab') as f:
        f.write(b'more')
    os.utime(growing / 'growing_0.mcap', ns=(1, 1))
    assert watcher.poll() == []                  # changed since the last poll
    assert watcher.poll() == [growing]
    assert watcher.poll() == []


def test_train_config_file_and_overrides(tmp_path) -> None:
    root = Path(__file__).resolve().parents[1]
    cfg = load_train_config(root / 'ros2_ws/src/tmaml_planner/config/train.yaml',
                            algorithm='t_maml_ddpg', k=2, seed=3)
    assert (cfg.algorithm, cfg.frames, cfg.seed) == ('t_maml_ddpg', 2, 3)
    assert cfg.ddpg == TrainConfig().ddpg
    (tmp_path / 'bad.yaml').write_text('nonsense_key: 1\n')
    with pytest.raises(ValueError, match='unknown training config keys'):
        load_train_config(tmp_path / 'bad.yaml')


def test_a_diverged_run_writes_no_checkpoint_and_stops(bags, tmp_path) -> None:
    """NaN weights: the last good policy and state stay, the session reports and stops."""
    trainer = BagTrainer(config())
    out = tmp_path / 'policy.pt'
    session = TrainingSession(trainer, out, updates_per_bag=10)
    session.queue([bags['a']])
    kinds = [e['event'] for _ in range(3) for e in session.step(20)]
    assert kinds == ['bag_added', 'progress', 'checkpoint']
    good = out.read_bytes(), session.state_path.read_bytes()
    with torch.no_grad():
        next(trainer.agent.actor.parameters()).fill_(float('nan'))
    session.queue([bags['b']])
    events = [e for _ in range(3) for e in session.step(20)]
    assert [e['event'] for e in events] == ['bag_added', 'progress', 'diverged']
    assert 'NaN or inf' in events[-1]['error'] and str(out) in events[-1]['error']
    assert (out.read_bytes(), session.state_path.read_bytes()) == good
    assert make_policy(str(out)).name == 't_ddpg_bags_u10'
    assert session.idle and session.diverged
    session.queue([bags['a']])
    assert session.step(20) == [] and trainer.updates == 20    # no more training

