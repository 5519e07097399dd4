"""The simulator as a Gymnasium environment, and Stable-Baselines3 trained on it (the peer)."""

from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from script_loader import load_script

from intersection_sim.env import IntersectionEnv
from tmaml_planner.features import FRAME_SIZE, make_frame
from tmaml_planner.gym_env import ENV_ID, LeftTurnEnv, make_env
from tmaml_planner.policies import ActorPolicy
from tmaml_planner.rollout import run_episodes, training_seed

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    return load_script(name, name)


@pytest.mark.filterwarnings('ignore::UserWarning')     # the checker's advice on Box ranges
def test_env_checker_passes_on_the_registered_env_and_the_k_frame_state():
    env = gymnasium.make(ENV_ID)
    assert isinstance(env.unwrapped, LeftTurnEnv)
    check_env(env.unwrapped)
    wrapped = make_env(k=4, stable_slots=True)
    check_env(wrapped)
    assert wrapped.observation_space.shape == (4 * FRAME_SIZE,)
    assert wrapped.action_space.low[0] == -6.0 and wrapped.action_space.high[0] == 3.0


def test_an_episode_is_the_simulators_and_the_state_is_the_trainers():
    """The same scenario and actions: IntersectionEnv's episode, run_episodes' states."""
    seed, k = 1_000_123, 4
    w = np.random.default_rng(0).normal(size=k * FRAME_SIZE)

    def act(state: np.ndarray) -> float:
        return float(4.0 * np.tanh(state @ w))

    env = make_env(k=k)
    state, info = env.reset(options={'scenario_seed': seed})
    assert info['scenario_seed'] == seed
    sim = IntersectionEnv()
    snap, _ = sim.reset(seed=seed, options={'episode_id': 0})
    np.testing.assert_array_equal(state[-FRAME_SIZE:], make_frame(snap))
    states, total, done = [state], 0.0, False
    while not done:
        a = act(state)
        state, r, term, trunc, info = env.step(np.array([a], dtype=np.float32))
        snap, r_sim, term_sim, trunc_sim, _ = sim.step(float(np.float32(a)))
        assert (r, term, trunc) == (r_sim, term_sim, trunc_sim)
        total += r
        done = term or trunc
        if not done:
            states.append(state)
    ep, = run_episodes([seed], lambda s, _: np.array([float(np.float32(act(x))) for x in s]),
                       k, record=True)
    assert ep.steps == len(states) and total == pytest.approx(ep.episode_return)
    np.testing.assert_allclose(np.stack(states), ep.states, atol=1e-6)
    assert info['outcome'] == ep.outcome


def test_scenarios_come_from_the_given_seeds_in_order_or_from_resets_seed():
    env = make_env(k=1, scenario_seeds=lambda i: training_seed(3, i))
    got = [env.reset()[1]['scenario_seed'] for _ in range(3)]
    assert got == [training_seed(3, i) for i in range(3)]
    a, b = make_env(), make_env()
    assert a.reset(seed=7)[1]['scenario_seed'] == b.reset(seed=7)[1]['scenario_seed']
    assert a.reset()[1]['scenario_seed'] == b.reset()[1]['scenario_seed']


@pytest.mark.parametrize('algo,k', [('td3', 4), ('ddpg', 1)])
def test_sb3_trains_on_it_and_its_actor_is_a_planner_checkpoint(tmp_path, monkeypatch,
                                                                 algo, k):
    peer = _script('sb3_peer')
    out = tmp_path / f'{algo}-k{k}-s1'
    path = peer.train(peer.Train(algo=algo, seed=1, episodes=2, k=k, learning_starts=150,
                                 hidden=(32, 32), out=out))
    from stable_baselines3 import DDPG, TD3
    model = (TD3 if algo == 'td3' else DDPG).load(out / 'model.zip', device='cpu')
    assert model.num_timesteps > 150            # it learned after the random steps
    policy = ActorPolicy(path)
    assert (policy.k, policy.name, policy.metadata['peer']) == (k, f'sb3_{algo}',
                                                                 'stable-baselines3')
    states = np.random.default_rng(0).uniform(-1, 1, size=(64, k * FRAME_SIZE))
    theirs, _ = model.predict(states.astype(np.float32), deterministic=True)
    ours = [policy.act(None, s.astype(np.float32)) for s in states]
    np.testing.assert_allclose(ours, theirs[:, 0], atol=1e-5)
    assert np.ptp(ours) > 0                      # not a constant: the comparison means something
    with pytest.raises(SystemExit, match='not a test bank'):
        peer.score(peer.Eval(policy=path, banks=(5,), record=False))
    # Recorded, the policy is kept in the results folder, where the reports at CleanRL's
    # ratio find it: one row per algorithm and k, for runs of their episode budget.
    ex = load_script('experiments', 'script_experiments_peer')
    monkeypatch.setattr(peer, 'RESULTS', tmp_path / 'results')
    monkeypatch.setattr(ex, 'PEERS', tmp_path / 'results')
    peer.score(peer.Eval(policy=path, banks=(), record=True))
    kept = tmp_path / 'results' / out.name / 'policy.pt'
    assert kept.read_bytes() == path.read_bytes()
    assert ex.peer_runs('learning', 2) == [(f'SB3 {algo.upper()}, k = {k}', 1, kept)]
    assert ex.peer_runs('cleanrl', 2000) == []          # another budget
    assert ex.peer_runs('full', 2) == []                # the paper-era ratio: no peer rows


def test_an_sb3_run_killed_mid_run_resumes_to_the_run_that_was_not(tmp_path, monkeypatch,
                                                                   capsys):
    """A checkpoint in the warm-up, a kill one episode later; the resumed run is the same."""
    import torch
    from stable_baselines3 import TD3
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    peer = _script('sb3_peer')
    # Two 300-step timeouts come first for this seed, so the checkpoint after episode 2 is
    # inside the 700 random steps: the resumed run goes on drawing them, then learns.
    kw = dict(algo='td3', seed=1, episodes=6, k=4, learning_starts=700, hidden=(16, 16),
              checkpoint_every=2)
    straight = peer.train(peer.Train(out=tmp_path / 'a', **kw))
    real = peer._make_checkpointer

    def killed_in_episode_3(*args, **kwargs):
        class Kill(BaseCallback):
            ended = 0

            def _on_step(self) -> bool:
                self.ended += int(np.sum(self.locals['dones']))
                if self.ended == 3:
                    raise KeyboardInterrupt
                return True
        return CallbackList([real(*args, **kwargs), Kill()])

    monkeypatch.setattr(peer, '_make_checkpointer', killed_in_episode_3)
    with pytest.raises(KeyboardInterrupt):
        peer.train(peer.Train(out=tmp_path / 'b', **kw))
    assert sorted(p.name for p in (tmp_path / 'b').iterdir()) == ['checkpoint-2', 'resume.json']
    # Another run's options on that folder are refused with what differs.
    with pytest.raises(SystemExit, match=r"another run .*'seed': \(1, 2\)"):
        peer.train(peer.Train(out=tmp_path / 'b', **{**kw, 'seed': 2}))
    monkeypatch.setattr(peer, '_make_checkpointer', real)
    capsys.readouterr()
    resumed = peer.train(peer.Train(out=tmp_path / 'b', **kw))
    assert 'resuming after episode 2 (600 steps)' in capsys.readouterr().out
    a, b = (torch.load(p, weights_only=False) for p in (straight, resumed))
    assert a['metadata']['env_steps'] == b['metadata']['env_steps'] > 700
    assert all(torch.equal(a['actor'][n], b['actor'][n]) for n in a['actor'])
    ma, mb = (TD3.load(tmp_path / d / 'model.zip', device='cpu') for d in 'ab')
    sa, sb = ma.policy.state_dict(), mb.policy.state_dict()     # critics and targets too
    assert ma._n_updates == mb._n_updates > 0
    assert all(torch.equal(sa[n], sb[n]) for n in sa)
    # Finished: the checkpoints are gone, and the same command does not train again.
    assert not list((tmp_path / 'b').glob('checkpoint-*'))
    assert peer.train(peer.Train(out=tmp_path / 'b', **kw)) == resumed
    assert 'already trained' in capsys.readouterr().out


def test_a_damaged_sb3_resume_file_is_refused_with_the_fix(tmp_path):
    peer = _script('sb3_peer')
    (tmp_path / 'resume.json').write_text('{"run": {}, "episodes": 4, "folder": "checkpoint-4"}')
    with pytest.raises(SystemExit, match=r'not a resume checkpoint .* delete .* to train the '
                                         r'run from the start'):
        peer.train(peer.Train(out=tmp_path, episodes=6, hidden=(16, 16)))


def test_the_cleanrl_grid_trains_the_sb3_peers_and_keeps_their_policies(tmp_path, monkeypatch):
    """Each peer is a 1-CPU task of the grid: trained (resumable), then kept for the reports."""
    ex = load_script('experiments', 'script_experiments_peer_task')
    peers = ex.make_preset('cleanrl').peers
    assert [(p.label, p.seed) for p in peers] == [
        (f'SB3 {a}, k = {k}', s) for a, k in (('TD3', 4), ('DDPG', 1)) for s in (0, 1, 2)]
    assert {(p.episodes, p.learning_starts) for p in peers} == {(2000, 10_000)}
    assert ex.make_preset('full').peers == () == ex.make_preset('learning').peers
    monkeypatch.setattr(ex, 'SB3_RUNS', tmp_path / 'runs')
    monkeypatch.setattr(ex, 'PEERS', tmp_path / 'results')
    monkeypatch.setattr(ex, 'RUNS', tmp_path / 'experiments')
    monkeypatch.setattr(ex, 'RESULTS', tmp_path / 'archive')
    peer = ex.PeerRun('ddpg', 1, 1, 2, 150)
    [o] = ex.peer_task(peer, str(ex.ROOT))
    kept = tmp_path / 'results' / 'ddpg-k1-s1' / 'policy.pt'
    assert o.rc == 0 and ex.peer_done(peer)
    assert kept.read_bytes() == (tmp_path / 'runs' / 'ddpg-k1-s1' / 'policy.pt').read_bytes()
    assert ex.peer_runs('cleanrl', 2) == [('SB3 DDPG, k = 1', 1, kept)]
    # Kept: the grid skips it without starting Ray (no session is needed).
    [skipped] = ex.train_grid([], tmp_path / 'experiments', None, peers=[peer])
    assert skipped.skipped and skipped.name == 'ddpg-k1-s1'
    # A folder holding another run's checkpoint fails this task only, with the reason logged.
    other = ex.PeerRun('td3', 4, 1, 2, 150)
    (tmp_path / 'runs' / other.name).mkdir()
    (tmp_path / 'runs' / other.name / 'resume.json').write_text(
        '{"run": {"seed": 9}, "episodes": 2, "finished": true, "folder": null}')
    [bad] = ex.peer_task(other, str(ex.ROOT))
    assert bad.rc == 1 and not ex.peer_done(other)
    assert 'holds a checkpoint of another run' in (
        tmp_path / 'runs' / other.name / 'train.log').read_text()
    # Status: a peer's episodes are those to its last checkpoint, or the budget once kept.
    (tmp_path / 'runs' / 'td3-k4-s0').mkdir()
    (tmp_path / 'runs' / 'td3-k4-s0' / 'resume.json').write_text(
        '{"run": {}, "episodes": 300, "folder": "checkpoint-300"}')
    monkeypatch.setattr(ex, 'PEERS', tmp_path / 'nothing kept')
    rows = {r['run']: r for r in ex.run_status('cleanrl') if r['label'].startswith('SB3')}
    assert len(rows) == 6 and not any(r['trained'] for r in rows.values())
    assert rows['td3-k4-s0']['episodes'] == 300 and rows['td3-k4-s2']['episodes'] == 0
