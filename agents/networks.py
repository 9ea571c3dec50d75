"""Network builders: every network an agent trains is rebuilt from a small JSON-able spec.

A policy file stores the spec next to the state dict, so loading a policy needs no code that
knows how it was trained: `build_network(spec)` makes the same module and the state dict fits.

Two kinds:

- `"mlp"`: fully connected layers with ReLU, optional dropout after each hidden layer (the
  distillation student uses 0.5, as in the paper) and an optional `tanh` output (actors of
  continuous policies), and optional layer normalisation before each hidden ReLU (OpenAI
  Baselines' DDPG, which the paper's racer teacher used, normalises its layers by default).
  Vector observations (Apple), Atari RAM (Gopher) and the racer's state.
- `"cnn"`: the Nature-DQN convolutional torso (Mnih et al. 2015: 32×8×8/4, 64×4×4/2, 64×3×3/1,
  then 512 units) for stacked frames, channels first or last.

Both scale their input by `input_scale` first (1/255 for bytes), so raw observations go in as the
env returns them, whatever their dtype. `agents.fast_mlp` trains MLPs without autograd.

Example::

    spec = mlp_spec(input_dim=8, output_dim=9, hidden_sizes=(64, 64))
    q_network = build_network(spec)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from agents.configs import DEVICES

OUTPUT_ACTIVATIONS = (None, "tanh")


def mlp_spec(
    input_dim: int,
    output_dim: int,
    hidden_sizes: Sequence[int] = (64, 64),
    dropout: float = 0.0,
    input_scale: float = 1.0,
    output_activation: str | None = None,
    layer_norm: bool = False,
) -> dict[str, Any]:
    """The spec of a multi-layer perceptron; see `build_network`."""
    return {
        "kind": "mlp",
        "input_dim": int(input_dim),
        "output_dim": int(output_dim),
        "hidden_sizes": [int(size) for size in hidden_sizes],
        "dropout": float(dropout),
        "input_scale": float(input_scale),
        "output_activation": output_activation,
        "layer_norm": bool(layer_norm),
    }


def cnn_spec(
    input_shape: Sequence[int],
    output_dim: int,
    channels_last: bool = True,
    hidden_size: int = 512,
    input_scale: float = 1.0 / 255.0,
) -> dict[str, Any]:
    """The spec of the Nature-DQN CNN; `input_shape` is one observation's shape as the env
    returns it, (H, W, C) when `channels_last` else (C, H, W)."""
    return {
        "kind": "cnn",
        "input_shape": [int(size) for size in input_shape],
        "output_dim": int(output_dim),
        "channels_last": bool(channels_last),
        "hidden_size": int(hidden_size),
        "input_scale": float(input_scale),
    }


def spec_for_observations(
    observation_space: spaces.Space,
    output_dim: int,
    hidden_sizes: Sequence[int] = (64, 64),
    dropout: float = 0.0,
) -> dict[str, Any]:
    """The usual network for an observation space: an MLP on flat vectors (bytes scaled by 1/255,
    e.g. Atari RAM), the Nature CNN on images, (H, W, C) or stacked (C, H, W) frames."""
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(f"networks read Box observations, got {observation_space}")
    is_bytes = observation_space.dtype == np.uint8
    if len(observation_space.shape) == 3:
        shape = observation_space.shape
        return cnn_spec(shape, output_dim, channels_last=shape[-1] < shape[0])
    return mlp_spec(
        input_dim=int(np.prod(observation_space.shape)),
        output_dim=output_dim,
        hidden_sizes=hidden_sizes,
        dropout=dropout,
        input_scale=1.0 / 255.0 if is_bytes else 1.0,
    )


class MLP(nn.Module):
    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        hidden_sizes: Sequence[int],
        dropout: float,
        input_scale: float,
        output_activation: str | None,
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        self.input_scale = input_scale
        layers: list[nn.Module] = [nn.Flatten()]
        width = input_dim
        for size in hidden_sizes:
            layers.append(nn.Linear(width, size))
            if layer_norm:
                layers.append(nn.LayerNorm(size))
            layers.append(nn.ReLU())
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
            width = size
        layers.append(nn.Linear(width, output_dim))
        if output_activation == "tanh":
            layers.append(nn.Tanh())
        self.layers = nn.Sequential(*layers)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        hidden = observations.float()
        if self.input_scale != 1.0:
            hidden = hidden * self.input_scale
        # Each layer's own forward, skipping nn.Sequential's per-module call machinery (hook
        # checks, a cost on small networks; docs/benchmarks.md): no hooks are used.
        for layer in self.layers:
            hidden = layer.forward(hidden)
        return hidden


class NatureCNN(nn.Module):
    def __init__(
        self,
        input_shape: Sequence[int],
        output_dim: int,
        channels_last: bool,
        hidden_size: int,
        input_scale: float,
    ) -> None:
        super().__init__()
        self.input_scale = input_scale
        self.channels_last = channels_last
        channels = input_shape[-1] if channels_last else input_shape[0]
        self.torso = nn.Sequential(
            nn.Conv2d(channels, 32, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            probe = torch.zeros(1, *input_shape)
            flat_size = self.torso(self._channels_first(probe)).shape[1]
        self.head = nn.Sequential(
            nn.Linear(flat_size, hidden_size), nn.ReLU(), nn.Linear(hidden_size, output_dim)
        )

    def _channels_first(self, observations: torch.Tensor) -> torch.Tensor:
        return observations.permute(0, 3, 1, 2) if self.channels_last else observations

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        scaled = observations.float() * self.input_scale
        return self.head(self.torso(self._channels_first(scaled)))


def build_network(spec: Mapping[str, Any]) -> nn.Module:
    """Build the module a spec from `mlp_spec` or `cnn_spec` (or its JSON round trip) describes."""
    kind = spec.get("kind")
    if kind == "mlp":
        if spec["output_activation"] not in OUTPUT_ACTIVATIONS:
            raise ValueError(
                f"unknown output_activation {spec['output_activation']!r}; "
                f"expected one of {OUTPUT_ACTIVATIONS}"
            )
        if not 0.0 <= spec["dropout"] < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {spec['dropout']}")
        return MLP(
            input_dim=spec["input_dim"],
            output_dim=spec["output_dim"],
            hidden_sizes=spec["hidden_sizes"],
            dropout=spec["dropout"],
            input_scale=spec["input_scale"],
            output_activation=spec["output_activation"],
            # Specs saved before layer normalisation existed have no key: plain layers.
            layer_norm=spec.get("layer_norm", False),
        )
    if kind == "cnn":
        if len(spec["input_shape"]) != 3:
            raise ValueError(f"a CNN needs 3-d observations, got shape {spec['input_shape']}")
        return NatureCNN(
            input_shape=spec["input_shape"],
            output_dim=spec["output_dim"],
            channels_last=spec["channels_last"],
            hidden_size=spec["hidden_size"],
            input_scale=spec["input_scale"],
        )
    raise ValueError(f"unknown network kind {kind!r}; expected 'mlp' or 'cnn'")


def resolve_device(device: str) -> torch.device:
    """`"auto"` is CUDA when available, else the CPU; asking for CUDA without it is an error."""
    if device not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {device!r}")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was asked for but torch sees no CUDA device")
    return torch.device(device)
