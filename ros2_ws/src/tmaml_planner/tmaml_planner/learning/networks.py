"""Actor and critic networks shared by DDPG, T-DDPG and T-MAML-DDPG."""

from __future__ import annotations

import torch
from torch import nn

from intersection_sim.reward import ACTION_MAX, ACTION_MIN

ACTIVATIONS = {'relu': nn.ReLU, 'silu': nn.SiLU, 'tanh': nn.Tanh, 'elu': nn.ELU}


def mlp(sizes: list[int], activation: str) -> nn.Sequential:
    """Build an MLP with ``activation`` between layers and none at the end."""
    if activation not in ACTIVATIONS:
        raise ValueError(f'unknown activation {activation!r}; choose from {sorted(ACTIVATIONS)}')
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy: tanh output rescaled to the acceleration range."""

    def __init__(self, state_dim: int, hidden: tuple[int, ...] = (256, 256),
                 activation: str = 'relu') -> None:
        """Create an actor for ``state_dim`` inputs."""
        super().__init__()
        self.net = mlp([state_dim, *hidden, 1], activation)
        self.action_scale = (ACTION_MAX - ACTION_MIN) / 2.0
        self.action_bias = (ACTION_MAX + ACTION_MIN) / 2.0

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """Acceleration in m/s^2, shape (batch, 1)."""
        return torch.tanh(self.net(state)) * self.action_scale + self.action_bias


class Critic(nn.Module):
    """Q(s, a) with the action scaled to [-1, 1] before it enters the network."""

    def __init__(self, state_dim: int, hidden: tuple[int, ...] = (256, 256),
                 activation: str = 'relu') -> None:
        """Create a critic for ``state_dim`` inputs and a scalar action."""
        super().__init__()
        self.net = mlp([state_dim + 1, *hidden, 1], activation)
        self.action_scale = (ACTION_MAX - ACTION_MIN) / 2.0
        self.action_bias = (ACTION_MAX + ACTION_MIN) / 2.0

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q value, shape (batch, 1)."""
        a = (action - self.action_bias) / self.action_scale
        return self.net(torch.cat([state, a], dim=-1))
