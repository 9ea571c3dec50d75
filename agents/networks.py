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
env returns them, whatever their dtype.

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
        # checks): that was a quarter of a 64x64 MLP's forward pass on a CPU, and no hooks are used.
        for layer in self.layers:
            hidden = layer.forward(hidden)
        return hidden


class MLPPasses:
    """An `MLP`'s forward and backward passes written out as tensor operations, without autograd.

    Written by hand for speed, for DDPG's updates (`agents.ddpg`): on a CPU core, autograd's graph
    bookkeeping was a fifth of an update of the racer's 64x64 networks, and a function of plain
    tensor operations is one that `torch.compile` can fuse (layer norm, ReLU and their backward
    passes into a few loops) without tracing autograd. The passes read the module's own
    parameters, so they always see its current weights; the arithmetic is autograd's (the same
    aten kernels; tested against it). No dropout: a network that has some is refused.

        passes = MLPPasses(mlp)
        outputs, tape = passes.forward(inputs)
        input_grad, parameter_grad = passes.backward(tape, outputs, grad_outputs)
    """

    def __init__(self, mlp: MLP) -> None:
        layers = [layer for layer in mlp.layers if not isinstance(layer, nn.Flatten)]
        if any(isinstance(layer, nn.Dropout) for layer in layers):
            raise ValueError("MLPPasses has no dropout: train networks with dropout by autograd")
        self.input_scale = mlp.input_scale
        self.tanh_output = isinstance(layers[-1], nn.Tanh)
        linears = [layer for layer in layers if isinstance(layer, nn.Linear)]
        norms = [layer for layer in layers if isinstance(layer, nn.LayerNorm)]
        self.hidden: list[tuple[nn.Linear, nn.LayerNorm | None]] = [
            (linear, norms[index] if norms else None) for index, linear in enumerate(linears[:-1])
        ]
        self.output = linears[-1]

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, list[Any]]:
        """The outputs and the tape the backward pass needs: each layer's input and its layer
        norm's statistics."""
        hidden = inputs if self.input_scale == 1.0 else inputs * self.input_scale
        tape: list[Any] = []
        for linear, norm in self.hidden:
            tape.append(hidden)
            hidden = torch.addmm(linear.bias, hidden, linear.weight.t())
            if norm is not None:
                normalised, mean, rstd = torch.ops.aten.native_layer_norm(
                    hidden, norm.normalized_shape, norm.weight, norm.bias, norm.eps
                )
                tape.append((hidden, mean, rstd))
                hidden = normalised
            hidden = torch.relu(hidden)
        tape.append(hidden)
        outputs = torch.addmm(self.output.bias, hidden, self.output.weight.t())
        return (torch.tanh(outputs) if self.tanh_output else outputs), tape

    def backward(
        self,
        tape: list[Any],
        outputs: torch.Tensor,
        grad_outputs: torch.Tensor,
        parameter_grad: bool = True,
        input_grad: bool = False,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The gradient with respect to the inputs (if `input_grad`) and to every parameter, as
        one flat tensor in `module.parameters()` order (if `parameter_grad`; the layout of
        `FlatParameters`), given the gradient with respect to the outputs of `forward`."""
        aten = torch.ops.aten
        grad = aten.tanh_backward(grad_outputs, outputs) if self.tanh_output else grad_outputs
        pieces: list[torch.Tensor] = []  # parameter gradients, last layer first
        position = len(tape) - 1
        if parameter_grad:
            pieces += [grad.sum(0), torch.mm(grad.t(), tape[position]).view(-1)]
        grad = torch.mm(grad, self.output.weight)
        for index in range(len(self.hidden) - 1, -1, -1):
            linear, norm = self.hidden[index]
            grad = aten.threshold_backward(grad, tape[position], 0)
            position -= 1
            if norm is not None:
                pre_norm, mean, rstd = tape[position]
                position -= 1
                grad, norm_weight_grad, norm_bias_grad = aten.native_layer_norm_backward(
                    grad, pre_norm, norm.normalized_shape, mean, rstd, norm.weight, norm.bias,
                    [True, parameter_grad, parameter_grad],
                )  # fmt: skip
                if parameter_grad:
                    pieces += [norm_bias_grad, norm_weight_grad]
            if parameter_grad:
                pieces += [grad.sum(0), torch.mm(grad.t(), tape[position]).view(-1)]
            if index > 0 or input_grad:
                grad = torch.mm(grad, linear.weight)
        input_gradient = None
        if input_grad:
            input_gradient = grad if self.input_scale == 1.0 else grad * self.input_scale
        return input_gradient, (torch.cat(pieces[::-1]) if parameter_grad else None)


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


class FlatParameters:
    """A module's parameters turned into views of one contiguous tensor, `data`.

    An optimiser step or a soft target update is then a few kernels over one tensor instead of a
    few per layer and per bias: on a CPU the racer teacher's small networks spend more time
    dispatching per-tensor work than doing it (`agents.ddpg`). A gradient in the same layout is
    what `MLPPasses.backward` returns. Written by hand: torch's `parameters_to_vector` copies
    instead of viewing.
    """

    def __init__(self, module: nn.Module) -> None:
        parameters = list(module.parameters())
        if not parameters:
            raise ValueError("the module has no parameters to flatten")
        first = parameters[0]
        total = sum(parameter.numel() for parameter in parameters)
        self.data = torch.empty(total, dtype=first.dtype, device=first.device)
        offset = 0
        with torch.no_grad():
            for parameter in parameters:
                size = parameter.numel()
                self.data[offset : offset + size].copy_(parameter.reshape(-1))
                parameter.data = self.data[offset : offset + size].view_as(parameter)
                offset += size
        self.parameters = parameters


DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str) -> torch.device:
    """`"auto"` is CUDA when available, else the CPU; asking for CUDA without it is an error."""
    if device not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {device!r}")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was asked for but torch sees no CUDA device")
    return torch.device(device)
