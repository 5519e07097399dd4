"""Policies behind one interface: the rule-based baseline and a checkpointed actor."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from intersection_sim.state import TrafficSnapshot
from tmaml_planner.checkpoint import (
    CheckpointError,
    check_compatible,
    file_sha256,
    load_checkpoint,
)
from tmaml_planner.features import FRAME_SIZE
from tmaml_planner.learning.networks import Actor
from tmaml_planner.rule_based import (
    RULE_POLICIES,
    TUNED_RULE_FILE,
    GapAcceptanceConfig,
    GapAcceptancePolicy,
    rule_config,
)
from tmaml_planner.safety_gate import GateConfig, trained_gate

CHECKPOINT_DIR = Path(__file__).resolve().parent / 'checkpoints'
# The shipped T-MAML-DDPG checkpoint trained behind the safety gate (0 s / 0 s margins), the
# one the planner runs by default; 't_maml_ddpg' is the paper's configuration, trained ungated.
DEFAULT_POLICY = 't_maml_ddpg_gated'


class Policy(Protocol):
    """What the planner needs of a policy."""

    name: str
    k: int   # frames in the state it expects
    stable_slots: bool   # its states keep a vehicle in one slot (features.FrameBuffer)
    trained_gate: GateConfig | None   # the safety gate it was trained behind (None: none)

    def reset(self) -> None:
        """Start a new episode."""

    def act(self, snap: TrafficSnapshot, state: np.ndarray) -> float:
        """Acceleration (m/s^2) for the snapshot and its stacked ``k``-frame state."""


class RuleBasedPolicy:
    """Adapter of :class:`GapAcceptancePolicy` to the policy interface.

    ``name`` is one of :data:`~tmaml_planner.rule_based.RULE_POLICIES`: ``rule_based``
    (Autoware's margins) or ``rule_tuned`` (the parameters tuned on the validation bank).
    """

    k = 1
    stable_slots = False
    trained_gate: GateConfig | None = None

    def __init__(self, name: str = 'rule_based') -> None:
        """Create the rule policy ``name``.

        Raises:
            CheckpointError: an unknown name or an unreadable tuned-rule file.
        """
        try:
            config = rule_config(name)
        except ValueError as exc:
            raise CheckpointError(str(exc)) from None
        self.name = name
        self._impl = GapAcceptancePolicy(config)

    @property
    def config(self) -> GapAcceptanceConfig:
        """The gap-acceptance parameters."""
        return self._impl.config

    def reset(self) -> None:
        """Reset the gap-acceptance timers."""
        self._impl.reset()

    def act(self, snap: TrafficSnapshot, state: np.ndarray) -> float:
        """Gap acceptance on the snapshot (the frame state is not used)."""
        return self._impl.act(snap)


class ActorPolicy:
    """A trained deterministic actor loaded from a checkpoint."""

    def __init__(self, path: str | os.PathLike[str], threads: int | None = None) -> None:
        """Load and check the checkpoint at ``path``.

        Raises:
            CheckpointError: unreadable file, wrong frame layout or wrong weights.
        """
        data = load_checkpoint(path)
        meta = data['metadata']
        check_compatible(meta, path)
        self.metadata = meta
        self.k = int(meta['k'])
        # Recorded since the option exists; a checkpoint without it stacks per frame.
        self.stable_slots = bool(meta.get('stable_slots', False))
        try:
            self.trained_gate = trained_gate(meta)
        except ValueError as exc:
            raise CheckpointError(f'checkpoint {path}: {exc}') from None
        self.name = str(meta.get('name', meta['algorithm']))
        state_dict = data.get('actor')
        if not isinstance(state_dict, dict):
            raise CheckpointError(f'checkpoint {path} holds no actor state_dict')
        first = state_dict.get('net.0.weight')
        if isinstance(first, torch.Tensor) and first.ndim == 2 and (
                first.shape[1] != self.k * FRAME_SIZE):
            n = int(first.shape[1])
            theirs = f' (k={n // FRAME_SIZE})' if n % FRAME_SIZE == 0 else ''
            raise CheckpointError(
                f'checkpoint {path}: actor weights do not fit its metadata: k={self.k} '
                f'means {self.k} x {FRAME_SIZE} = {self.k * FRAME_SIZE} inputs, the actor '
                f'takes {n}{theirs}. Save the checkpoint again with the k it was trained '
                f'with, or retrain')
        self.actor = Actor(self.k * FRAME_SIZE, tuple(meta['hidden']), meta['activation'])
        try:
            self.actor.load_state_dict(state_dict, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f'checkpoint {path}: actor weights do not fit the network '
                                  f'its metadata describes ({meta["hidden"]}, '
                                  f'{meta["activation"]}): {exc}') from exc
        self.actor.eval()
        if threads is not None:
            torch.set_num_threads(threads)

    def reset(self) -> None:
        """Stateless: nothing to reset."""

    @torch.no_grad()
    def act(self, snap: TrafficSnapshot, state: np.ndarray) -> float:
        """Deterministic action of the actor."""
        x = torch.as_tensor(state, dtype=torch.float32).unsqueeze(0)
        return float(self.actor(x)[0, 0])


def resolve_checkpoint(spec: str) -> Path:
    """Find a checkpoint from a file path or the name of a shipped checkpoint."""
    p = Path(spec)
    if p.suffix == '.pt' and p.is_dir():
        raise CheckpointError(f'checkpoint {p} is a directory, not a checkpoint file; pass '
                              f'the .pt file itself')
    if p.suffix == '.pt' and p.exists():
        return p
    shipped = CHECKPOINT_DIR / f'{spec}.pt'
    if shipped.exists():
        return shipped
    known = sorted(x.stem for x in CHECKPOINT_DIR.glob('*.pt')) if CHECKPOINT_DIR.exists() else []
    raise CheckpointError(f'no checkpoint {spec!r}: not an existing .pt file and not a shipped '
                          f'checkpoint name (shipped: {known or "none"})')


def policy_digest(spec: str) -> str:
    """Return the SHA-256 of the file behind ``spec`` ('' for the default rule: none).

    The tuned rule's parameter file, or the checkpoint of a path or a shipped name: what
    a cached evaluation of the policy is valid for.
    """
    if spec == 'rule_tuned':
        return file_sha256(TUNED_RULE_FILE)
    return '' if spec in RULE_POLICIES else file_sha256(resolve_checkpoint(spec))


def make_policy(spec: str, threads: int | None = None) -> Policy:
    """Make a rule policy (``'rule_based'``, ``'rule_tuned'``), a shipped checkpoint, or a .pt."""
    if spec in RULE_POLICIES:
        return RuleBasedPolicy(spec)
    return ActorPolicy(resolve_checkpoint(spec), threads=threads)


@dataclass(frozen=True)
class LoadedPolicy:
    """A policy with the spec it was made from and the file it was loaded from.

    Attributes:
        spec: what :func:`make_policy` was given.
        policy: the policy.
        path: the checkpoint file (``None`` for the rule-based policy).
        digest: SHA-256 of that file when it was loaded ('' for the rule-based policy).
    """

    spec: str
    policy: Policy
    path: Path | None = None
    digest: str = ''


def load_policy(spec: str, threads: int | None = None) -> LoadedPolicy:
    """:func:`make_policy`, remembering the file and its digest (see :func:`reload_policy`).

    Raises:
        CheckpointError: as :func:`make_policy`.
    """
    if spec in RULE_POLICIES:
        return LoadedPolicy(spec, RuleBasedPolicy(spec))
    path = resolve_checkpoint(spec)
    digest = file_sha256(path)
    return LoadedPolicy(spec, ActorPolicy(path, threads=threads), path, digest)


def reload_policy(current: LoadedPolicy, threads: int | None = None) -> LoadedPolicy | None:
    """Load ``current.spec`` again if its file changed; ``None`` when it did not.

    The file is compared by content (SHA-256), so rewriting the same checkpoint, or
    touching it, reloads nothing.

    Raises:
        CheckpointError: the file is now missing, unreadable or incompatible (the caller
            keeps ``current``).
    """
    if current.path is None:
        return None
    path = resolve_checkpoint(current.spec)
    if path == current.path and file_sha256(path) == current.digest:
        return None
    return load_policy(current.spec, threads=threads)
