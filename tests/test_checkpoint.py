"""Checkpoints: round trip, atomic writes, safe loading and clear mismatch errors."""

import pathlib

import numpy as np
import pytest
import torch

from tmaml_planner import checkpoint, policies
from tmaml_planner.checkpoint import (
    REQUIRED_METADATA,
    CheckpointError,
    NonFiniteWeightsError,
    check_compatible,
    file_sha256,
    load_checkpoint,
    make_metadata,
    save_checkpoint,
)
from tmaml_planner.features import FRAME_LAYOUT_VERSION, FRAME_SIZE
from tmaml_planner.learning.networks import Actor
from tmaml_planner.policies import ActorPolicy, resolve_checkpoint

K = 4
HIDDEN = (32, 16)


class Payload:
    """Pickles to a call of ``Path.touch``: code that must never run on load."""

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (self.marker,))


def make_actor(k: int = K, hidden=HIDDEN, activation: str = 'tanh') -> Actor:
    torch.manual_seed(0)
    return Actor(k * FRAME_SIZE, hidden, activation)


def write(path, k: int = K, hidden=HIDDEN, **meta_overrides) -> Actor:
    actor = make_actor(k, hidden)
    meta = make_metadata('t_maml_ddpg', k=k, hidden=hidden, activation='tanh', name='test')
    meta.update(meta_overrides)
    save_checkpoint(path, meta, {'actor': actor.state_dict()})
    return actor


def test_round_trip_gives_identical_actions(tmp_path):
    path = tmp_path / 'model.pt'
    actor = write(path)
    pol = ActorPolicy(path)
    assert pol.k == K
    assert pol.name == 'test'
    assert pol.metadata['algorithm'] == 't_maml_ddpg'
    assert pol.metadata['hidden'] == list(HIDDEN)
    rng = np.random.default_rng(0)
    states = rng.uniform(-1, 1, size=(20, K * FRAME_SIZE)).astype(np.float32)
    with torch.no_grad():
        expected = [float(actor(torch.from_numpy(s)[None])[0, 0]) for s in states]
    got = [pol.act(None, s) for s in states]
    assert got == expected                          # bit for bit
    assert len(set(got)) > 1                        # not a constant output
    assert all(-6.0 <= a <= 3.0 for a in got)


def test_save_leaves_no_temp_files_and_overwrites(tmp_path):
    path = tmp_path / 'sub' / 'model.pt'
    write(path)
    write(path, hidden=(8,))
    assert [p.name for p in path.parent.iterdir()] == ['model.pt']
    assert load_checkpoint(path)['metadata']['hidden'] == [8]


def test_failing_save_keeps_the_old_file_intact(tmp_path, monkeypatch):
    path = tmp_path / 'model.pt'
    write(path)
    before = file_sha256(path)

    def broken_save(obj, f, *args, **kwargs):
        f.write(b'half a checkpoint')
        raise OSError('disk full')

    monkeypatch.setattr(checkpoint.torch, 'save', broken_save)
    with pytest.raises(OSError, match='disk full'):
        write(path, hidden=(8,))
    monkeypatch.undo()
    assert file_sha256(path) == before
    assert [p.name for p in tmp_path.iterdir()] == ['model.pt']
    assert ActorPolicy(path).metadata['hidden'] == list(HIDDEN)


def test_pickled_code_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / 'payload-ran'
    path = tmp_path / 'evil.pt'
    meta = make_metadata('ddpg', k=1, hidden=HIDDEN, activation='tanh')
    torch.save({'metadata': meta, 'actor': {}, 'extra': Payload(marker)}, path)
    with pytest.raises(CheckpointError, match='is not a weights-only file') as err:
        load_checkpoint(path)
    assert 'weights_only=False' not in str(err.value)     # torch's advice is not passed on
    assert 'Unsupported global' in str(err.value) and '\n' not in str(err.value)
    with pytest.raises(CheckpointError):
        ActorPolicy(path)
    assert not marker.exists()
    # the payload is real: an unsafe load would have run it
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_missing_file(tmp_path):
    path = tmp_path / 'nope.pt'
    with pytest.raises(CheckpointError, match='nope.pt does not exist'):
        ActorPolicy(path)


@pytest.mark.parametrize('key', REQUIRED_METADATA)
def test_missing_metadata_key_is_named(tmp_path, key):
    path = tmp_path / 'model.pt'
    meta = make_metadata('ddpg', k=1, hidden=HIDDEN, activation='tanh')
    del meta[key]
    save_checkpoint(path, meta, {'actor': make_actor(1).state_dict()})
    with pytest.raises(CheckpointError, match=f"missing \\['{key}'\\]"):
        ActorPolicy(path)


def test_no_metadata_at_all(tmp_path):
    path = tmp_path / 'bare.pt'
    torch.save(make_actor().state_dict(), path)
    with pytest.raises(CheckpointError, match='no metadata'):
        load_checkpoint(path)


def test_wrong_frame_layout_version_names_both_sides(tmp_path):
    path = tmp_path / 'old.pt'
    write(path, frame_layout_version=FRAME_LAYOUT_VERSION + 7)
    with pytest.raises(CheckpointError) as exc:
        ActorPolicy(path)
    msg = str(exc.value)
    assert f"checkpoint has {{'frame_layout_version': {FRAME_LAYOUT_VERSION + 7}" in msg
    assert f"planner expects {{'frame_layout_version': {FRAME_LAYOUT_VERSION}" in msg


def test_wrong_frame_size_names_both_sides(tmp_path):
    path = tmp_path / 'wide.pt'
    write(path, frame_size=FRAME_SIZE + 1)
    with pytest.raises(CheckpointError, match=f"'frame_size': {FRAME_SIZE + 1}.*"
                                              f"'frame_size': {FRAME_SIZE}"):
        ActorPolicy(path)


def test_wrong_k_names_both_sides(tmp_path):
    path = tmp_path / 'k1.pt'
    write(path, k=1)
    meta = load_checkpoint(path)['metadata']
    check_compatible(meta, path, k=1)
    with pytest.raises(CheckpointError) as exc:
        check_compatible(meta, path, k=K)
    msg = str(exc.value)
    assert 'checkpoint has {' in msg and "'k': 1}" in msg
    assert 'planner expects {' in msg and f"'k': {K}}}" in msg


def test_weights_that_do_not_fit_the_hidden_sizes(tmp_path):
    path = tmp_path / 'model.pt'
    meta = make_metadata('t_ddpg', k=K, hidden=(64, 64), activation='tanh')
    save_checkpoint(path, meta, {'actor': make_actor(K, (32, 32)).state_dict()})
    with pytest.raises(CheckpointError, match=r'do not fit.*\[64, 64\]'):
        ActorPolicy(path)
    meta = make_metadata('t_ddpg', k=K, hidden=(32,), activation='tanh')
    save_checkpoint(path, meta, {'actor': make_actor(K, (32, 32)).state_dict()})
    with pytest.raises(CheckpointError, match='do not fit'):
        ActorPolicy(path)


def test_missing_or_extra_weights_do_not_fit(tmp_path):
    path = tmp_path / 'model.pt'
    meta = make_metadata('t_ddpg', k=K, hidden=HIDDEN, activation='tanh')
    missing = make_actor().state_dict()
    del missing['net.0.bias']
    save_checkpoint(path, meta, {'actor': missing})
    with pytest.raises(CheckpointError, match='net.0.bias'):
        ActorPolicy(path)
    extra = dict(make_actor().state_dict(), **{'net.9.weight': torch.zeros(1)})
    save_checkpoint(path, meta, {'actor': extra})
    with pytest.raises(CheckpointError, match='net.9.weight'):
        ActorPolicy(path)
    save_checkpoint(path, meta, {'critic': make_actor().state_dict()})
    with pytest.raises(CheckpointError, match='no actor'):
        ActorPolicy(path)


def test_weights_for_another_k_do_not_fit(tmp_path):
    path = tmp_path / 'model.pt'
    meta = make_metadata('t_ddpg', k=K, hidden=HIDDEN, activation='tanh')
    save_checkpoint(path, meta, {'actor': make_actor(1).state_dict()})
    with pytest.raises(CheckpointError, match='do not fit'):
        ActorPolicy(path)


def test_resolve_checkpoint_lists_the_shipped_names(tmp_path, monkeypatch):
    shipped = tmp_path / 'checkpoints'
    shipped.mkdir()
    for name in ('t_ddpg_k4', 'ddpg_k1'):
        write(shipped / f'{name}.pt')
    monkeypatch.setattr(policies, 'CHECKPOINT_DIR', shipped)
    assert resolve_checkpoint('ddpg_k1') == shipped / 'ddpg_k1.pt'
    other = tmp_path / 'mine.pt'
    write(other)
    assert resolve_checkpoint(str(other)) == other
    with pytest.raises(CheckpointError, match=r"'no_such'.*shipped: \['ddpg_k1', 't_ddpg_k4'\]"):
        resolve_checkpoint('no_such')
    monkeypatch.setattr(policies, 'CHECKPOINT_DIR', tmp_path / 'absent')
    with pytest.raises(CheckpointError, match='shipped: none'):
        resolve_checkpoint('t_ddpg_k4')


@pytest.mark.parametrize(('meta', 'needle'), [
    ({'activation': 'gelu_new'}, "unknown activation 'gelu_new'"),
    ({'hidden': [10**9, 16]}, 'hidden is'),
    ({'hidden': [-32, 16]}, 'hidden is'),
    ({'hidden': [32.5, 16]}, 'hidden is'),
    ({'hidden': []}, 'hidden is'),
    ({'hidden': 'big'}, 'hidden is'),
    ({'k': 2.5}, 'k is 2.5'),
    ({'k': True}, 'k is True'),
    ({'k': 0}, 'k is 0'),
    ({'k': 10**6}, 'k is 1000000'),
    ({'algorithm': 'sac'}, "unknown algorithm 'sac'"),
])
def test_bad_network_metadata_is_refused_in_one_line(tmp_path, meta, needle):
    """Metadata that crashed the planner at start (or a running planner on a policy change)."""
    path = tmp_path / 'bad.pt'
    good = make_metadata('t_maml_ddpg', k=K, hidden=HIDDEN, activation='tanh')
    save_checkpoint(path, {**good, **meta}, {'actor': make_actor().state_dict()})
    with pytest.raises(CheckpointError, match='bad.pt: ') as err:
        ActorPolicy(path)
    assert needle in str(err.value) and '\n' not in str(err.value)


@pytest.mark.parametrize('bad', [float('nan'), float('inf')])
def test_non_finite_weights_are_refused_at_load(tmp_path, bad):
    path = tmp_path / 'diverged.pt'
    actor = make_actor()
    sd = actor.state_dict()
    sd['net.2.bias'][0] = bad
    meta = make_metadata('t_ddpg', k=K, hidden=HIDDEN, activation='tanh')
    with pytest.raises(NonFiniteWeightsError, match=r'not writing .*diverged\.pt'):
        save_checkpoint(path, meta, {'actor': sd})
    assert not path.exists()
    torch.save({'metadata': meta, 'actor': sd}, path)     # written by something else
    with pytest.raises(CheckpointError, match=r'actor\.net\.2\.bias holds NaN or inf'):
        load_checkpoint(path)


def test_a_directory_named_like_a_checkpoint_is_refused(tmp_path):
    path = tmp_path / 'x.pt'
    path.mkdir()
    with pytest.raises(CheckpointError, match='x.pt is a directory'):
        policies.load_policy(str(path))


def test_garbage_is_not_a_weights_only_file(tmp_path):
    path = tmp_path / 'garbage.pt'
    path.write_bytes(b'not a checkpoint' * 10)
    with pytest.raises(CheckpointError, match='garbage.pt is not a weights-only file') as err:
        load_checkpoint(path)
    assert 'weights_only=False' not in str(err.value) and '\n' not in str(err.value)


def test_save_checkpoint_refuses_non_finite_tensors(tmp_path) -> None:
    path = tmp_path / 'x.pt'
    save_checkpoint(path, {'note': 'ok'}, {'w': torch.ones(2)})
    before = path.read_bytes()
    with pytest.raises(NonFiniteWeightsError, match=r'not writing .*x\.pt: w holds NaN'):
        save_checkpoint(path, {'note': 'bad'}, {'w': torch.tensor([1.0, float('inf')])})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ['x.pt']      # no temp file left


def test_a_checkpoint_says_which_gate_its_actor_was_trained_behind(tmp_path):
    """The planner core flags a gate-trained actor deployed without its gate."""
    from tmaml_planner.planner_core import PlannerCore
    from tmaml_planner.safety_gate import GateConfig, SafetyGate
    zero = GateConfig(margin_before=0.0, margin_after=0.0)
    write(tmp_path / 'gated.pt', train_config={
        'train_gate': True, 'gate': {'margin_before': 0.0, 'margin_after': 0.0}})
    write(tmp_path / 'plain.pt', train_config={'train_gate': False})
    gated, plain = ActorPolicy(tmp_path / 'gated.pt'), ActorPolicy(tmp_path / 'plain.pt')
    assert gated.trained_gate == zero and plain.trained_gate is None
    assert ActorPolicy(policies.resolve_checkpoint('t_ddpg')).trained_gate is None
    core = PlannerCore(gated, gate=SafetyGate(zero))
    assert core.deployment_warning() is None
    core.gate = SafetyGate()
    assert 'trained behind the safety gate with margins 0 s / 0 s' in core.deployment_warning()
    core.gate = None
    assert 'runs here without it' in core.deployment_warning()
    core.set_policy(plain)
    assert core.deployment_warning() is None
    # A damaged record of the gate is refused like any other damaged metadata.
    write(tmp_path / 'bad.pt', train_config={'train_gate': True, 'gate': {'margin_after': 'x'}})
    with pytest.raises(CheckpointError, match=r'bad.pt: train_config.gate: margins must be'):
        ActorPolicy(tmp_path / 'bad.pt')
