"""The hand-written-gradient fast path for small MLPs: passes without autograd, flat parameters.

DDPG's update (`agents.ddpg`) on the racer's 64x64 networks is a few small matrix products; on a
CPU core the machinery around them (autograd's graph, torch.optim's per-step Python, one kernel
per layer and per bias) costs as much as the arithmetic. This module removes that machinery and
keeps the arithmetic bitwise autograd's and torch.optim's (the same aten kernels; tested against
them):

- `MLPPasses`: an `agents.networks.MLP`'s forward and backward passes as plain tensor operations,
  which `torch.compile` can also fuse (layer norm, ReLU and their backward passes);
- `FlatParameters`: a module's parameters as views of one contiguous tensor, so that
- `FlatAdam` (torch's Adam on that one tensor) and `soft_update` (a target network's
  θ′ ← τθ + (1 − τ)θ′) are a few kernels for a whole network.

What each piece saved is measured in docs/benchmarks.md (Training (continuous)).

    passes = MLPPasses(mlp)
    outputs, tape = passes.forward(inputs)
    input_grad, parameter_grad = passes.backward(tape, outputs, grad_outputs)
    FlatAdam(FlatParameters(mlp), lr=1e-3).step(parameter_grad)
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from agents.networks import MLP


class MLPPasses:
    """An `MLP`'s forward and backward passes written out as tensor operations, without autograd.

    The passes read the module's own parameters, so they always see its current weights. No
    dropout: a network that has some is refused."""

    def __init__(self, mlp: nn.Module) -> None:
        if not isinstance(mlp, MLP):
            raise ValueError(f"MLPPasses takes an agents.networks.MLP, got {type(mlp).__name__}")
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
                    grad,
                    pre_norm,
                    norm.normalized_shape,
                    mean,
                    rstd,
                    norm.weight,
                    norm.bias,
                    [True, parameter_grad, parameter_grad],
                )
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


class FlatParameters:
    """A module's parameters turned into views of one contiguous tensor, `data`.

    A gradient in the same layout is what `MLPPasses.backward` returns. Written by hand: torch's
    `parameters_to_vector` copies instead of viewing."""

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


@torch.no_grad()
def soft_update(target: FlatParameters, source: FlatParameters, tau: float) -> None:
    """θ′ ← τθ + (1 − τ)θ′ for every parameter of a network, in one kernel."""
    if target.data.shape != source.data.shape:
        raise ValueError("target and source networks have different parameters")
    target.data.lerp_(source.data, tau)


class FlatAdam:
    """torch.optim.Adam's update (β 0.9 and 0.999, ε 1e-8, no weight decay: its defaults) on the
    one flat tensor of a `FlatParameters`, in five kernels; the arithmetic is torch's."""

    def __init__(
        self,
        parameters: FlatParameters,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if lr <= 0:
            raise ValueError(f"lr must be positive, got {lr}")
        self.parameters = parameters
        self.lr, self.betas, self.eps = lr, betas, eps
        self.exp_avg = torch.zeros_like(parameters.data)
        self.exp_avg_sq = torch.zeros_like(parameters.data)
        self.steps = 0

    @torch.no_grad()
    def step(self, grad: torch.Tensor) -> None:
        """One step along `grad`, the gradient of the loss with respect to `parameters.data`."""
        beta1, beta2 = self.betas
        self.steps += 1
        self.exp_avg.lerp_(grad, 1 - beta1)
        self.exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        bias_correction1 = 1 - beta1**self.steps
        bias_correction2_sqrt = (1 - beta2**self.steps) ** 0.5
        denominator = (self.exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(self.eps)
        self.parameters.data.addcdiv_(self.exp_avg, denominator, value=-self.lr / bias_correction1)

    def state(self) -> dict[str, Any]:
        """The moments and the step count, to resume from."""
        return {"exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "steps": self.steps}

    def restore(self, state: dict[str, Any]) -> None:
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
        self.steps = int(state["steps"])
