"""Checkpoints: plain state_dicts plus plain metadata, written atomically, loaded safely.

Loading uses ``torch.load(weights_only=True)`` (no pickle code execution) and checks the
metadata against what the caller runs with before any weight is used.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import torch

from tmaml_planner.features import FRAME_LAYOUT_VERSION, FRAME_SIZE
from tmaml_planner.learning.networks import ACTIVATIONS

# Here, not with the agents (learning.agents), so that loading a checkpoint to evaluate it
# runs none of the training code: evaluation.source_fingerprint leaves that code out.
ALGORITHMS = ('ddpg', 't_ddpg', 't_maml_ddpg')
"""The learned models: DDPG (k = 1), T-DDPG (k stacked frames) and T-MAML-DDPG."""

CHECKPOINT_FORMAT = 'tmaml-checkpoint'
CHECKPOINT_VERSION = 1
REQUIRED_METADATA = ('format', 'version', 'algorithm', 'k', 'frame_layout_version',
                     'frame_size', 'hidden', 'activation')
MAX_K = 64              # frames per state a checkpoint may ask for
MAX_LAYERS = 8          # hidden layers
MAX_WIDTH = 4096        # units per hidden layer


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used: unreadable, malformed or built for other inputs."""


class NonFiniteWeightsError(CheckpointError):
    """Weights that hold NaN or inf: :func:`save_checkpoint` does not write them."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            h.update(block)
    return h.hexdigest()


def make_metadata(algorithm: str, k: int, hidden: tuple[int, ...], activation: str,
                  **extra: Any) -> dict[str, Any]:
    """Metadata for a checkpoint of the current frame layout."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f'unknown algorithm {algorithm!r}; expected one of {ALGORITHMS}')
    return {'format': CHECKPOINT_FORMAT, 'version': CHECKPOINT_VERSION,
            'algorithm': algorithm, 'k': int(k), 'frame_layout_version': FRAME_LAYOUT_VERSION,
            'frame_size': FRAME_SIZE, 'hidden': [int(h) for h in hidden],
            'activation': activation, **extra}


def save_checkpoint(path: str | os.PathLike[str], metadata: dict[str, Any],
                    tensors: dict[str, Any]) -> Path:
    """Write ``{'metadata': ..., **tensors}`` atomically (temp file, fsync, rename).

    Raises:
        NonFiniteWeightsError: a tensor holds NaN or inf (a diverged run); nothing is
            written and a file already at ``path`` is kept.
    """
    target = Path(path)
    problem = non_finite_tensor(tensors)
    if problem:
        raise NonFiniteWeightsError(f'not writing {target}: {problem}; the file there '
                                    f'(if any) is kept')
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{target.name}.', suffix='.tmp', dir=target.parent)
    try:
        with os.fdopen(fd, 'wb') as f:
            torch.save({'metadata': metadata, **tensors}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return target


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` and check its metadata.

    Raises:
        CheckpointError: missing file, unreadable content or incomplete metadata.
    """
    p = Path(path)
    if p.is_dir():
        raise CheckpointError(f'checkpoint {p} is a directory, not a checkpoint file; pass '
                              f'the .pt file itself')
    if not p.is_file():
        raise CheckpointError(f'checkpoint {p} does not exist; pass an existing .pt file '
                              f'(the shipped ones are in tmaml_planner/checkpoints/)')
    try:
        data = torch.load(p, map_location='cpu', weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means unusable
        raise CheckpointError(f'checkpoint {p} is not a weights-only file: torch.load with '
                              f'weights_only=True refused it ({_torch_reason(exc)}); only '
                              f'checkpoints '
                              f'written by tmaml_planner.checkpoint.save_checkpoint (plain '
                              f'tensors and metadata) are loaded') from None
    if not isinstance(data, dict) or not isinstance(data.get('metadata'), dict):
        raise CheckpointError(f'checkpoint {p} has no metadata dict; it was not written by '
                              f'tmaml_planner.checkpoint.save_checkpoint')
    meta = data['metadata']
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing or meta.get('format') != CHECKPOINT_FORMAT:
        raise CheckpointError(f'checkpoint {p} metadata is incomplete (missing {missing}, '
                              f'format {meta.get("format")!r})')
    if meta['version'] != CHECKPOINT_VERSION:
        raise CheckpointError(f'checkpoint {p} has format version {meta["version"]}, this '
                              f'code reads version {CHECKPOINT_VERSION}')
    problem = metadata_problem(meta) or non_finite_tensor(data)
    if problem:
        raise CheckpointError(f'checkpoint {p}: {problem}')
    return dict(data)


def _torch_reason(exc: Exception) -> str:
    """Return the reason in torch's load error, without its advice (weights_only=False)."""
    text = str(exc)
    found = re.search(r'WeightsUnpickler error:\s*(.+?)(?:\.\s|\n\n|$)', text, re.S)
    if found:
        return found.group(1).strip().splitlines()[0]
    return text.strip().splitlines()[0] if text.strip() else type(exc).__name__


def _whole(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def metadata_problem(meta: dict[str, Any]) -> str:
    """Why the network metadata cannot describe a usable actor ('' when it can)."""
    if meta['algorithm'] not in ALGORITHMS:
        return f'unknown algorithm {meta["algorithm"]!r} (known: {list(ALGORITHMS)})'
    k = meta['k']
    if not _whole(k) or not 1 <= k <= MAX_K:
        return f'k is {k!r}: frames per state must be a whole number in 1-{MAX_K}'
    hidden = meta['hidden']
    if (not isinstance(hidden, list | tuple) or not 1 <= len(hidden) <= MAX_LAYERS
            or not all(_whole(h) and 1 <= h <= MAX_WIDTH for h in hidden)):
        return (f'hidden is {hidden!r}: 1-{MAX_LAYERS} layer widths, whole numbers in '
                f'1-{MAX_WIDTH}')
    if meta['activation'] not in ACTIVATIONS:
        return f'unknown activation {meta["activation"]!r} (known: {sorted(ACTIVATIONS)})'
    return ''


def non_finite_tensor(data: dict[str, Any], prefix: str = '') -> str:
    """Name the first tensor holding NaN or inf ('' when every tensor is finite)."""
    for key, value in data.items():
        name = f'{prefix}{key}'
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(
                torch.isfinite(value).all()):
            return (f'{name} holds NaN or inf weights ({int((~torch.isfinite(value)).sum())} '
                    f'of {value.numel()}): the training run that wrote it diverged')
        if isinstance(value, dict):
            found = non_finite_tensor(value, f'{name}.')
            if found:
                return found
    return ''


def check_compatible(meta: dict[str, Any], path: str | os.PathLike[str], *,
                     k: int | None = None) -> None:
    """Raise if the checkpoint's inputs differ from this code's frame layout (or ``k``)."""
    mine = {'frame_layout_version': FRAME_LAYOUT_VERSION, 'frame_size': FRAME_SIZE}
    if k is not None:
        mine['k'] = k
    theirs = {key: meta.get(key) for key in mine}
    if theirs != mine:
        raise CheckpointError(f'checkpoint {path} does not match this planner: checkpoint '
                              f'has {theirs}, planner expects {mine}. Retrain the model or '
                              f'use a planner built for that frame layout.')
