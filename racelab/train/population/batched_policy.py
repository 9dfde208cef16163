"""K rsl-rl `MLPModel`s of one shape run as one batched network (grouped matrix products).

Each member keeps its own rsl-rl `MLPModel` (actor or critic): its parameters are the leaves the
optimiser steps, its state dict is what a lone run checkpoints and its `as_jit()` is what `platform
export` and `policy.pt` use. The batched forward stacks the K members' weights of each linear layer into
one (K, out, in) tensor and multiplies all members' inputs (K, B, in) with one `torch.baddbmm`; the
activations, the observation normaliser and the Gaussian head are element-wise over the stacked batch.

Why grouped `baddbmm` and not `torch.func.stack_module_state` + `functional_call` under `vmap`: an rsl-rl
`MLPModel` forward is more than its MLP (observation groups from a TensorDict, a torch `Normal` kept as
module state, a normaliser whose buffers rsl-rl replaces), none of which vmaps cleanly, and a vmapped
`linear` lowers to the same batched products anyway. Written out, the batched path is a handful of plain
tensor operations with fixed shapes (what a CUDA graph captures) and each member's arithmetic is visibly
the lone model's. `BatchedLinear` also fixes the backward's products to the orientation `F.linear`'s
backward uses (∂W = gᵀx, not (xᵀg)ᵀ): autograd's own rule for `baddbmm` multiplies the other way round,
which for the 4-action output layer rounds differently on the CPU; and a one-output layer runs as one
`addmm` per member on the CPU (its batched matrix-vector product rounds differently too). With these two
the batched forward and backward of member k are `F.linear`'s to the bit on the CPU, and the
population's exactness test holds (to 1e-5, and in practice to the bit) against the single-run trainer.

Stacking copies the weights once per forward (a few hundred kB per member); autograd routes the
gradients of the stacked tensors back to each member's own parameters, so clipping and Adam see them as
a lone run does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
from rsl_rl.models import MLPModel
from tensordict import TensorDict
from torch.distributions import Normal


class BatchedLinear(torch.autograd.Function):
    """y = x Wᵀ + b for K members at once: x (K, B, in), W (K, out, in), b (K, out) → y (K, B, out), with
    `F.linear`'s backward products per member (∂x = g W, ∂W = gᵀ x, ∂b = Σ_B g).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """The product y = x Wᵀ + b of every member."""
        ctx.save_for_backward(x, weight)
        if weight.shape[1] == 1 and x.device.type == "cpu":
            # A one-output layer (the value head) is a matrix-vector product, which the CPU's batched
            # kernel rounds differently from the single one: one addmm per member, as F.linear.
            return torch.stack([torch.addmm(b, xk, w.t()) for xk, w, b in zip(x, weight, bias, strict=True)])
        return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        """∂x, ∂W, ∂b of member k from its ∂y = grad[k], with `F.linear`'s products."""
        x, weight = ctx.saved_tensors
        grad_x = torch.bmm(grad, weight) if ctx.needs_input_grad[0] else None
        grad_w = torch.bmm(grad.transpose(1, 2), x) if ctx.needs_input_grad[1] else None
        grad_b = grad.sum(dim=1) if ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b


class BatchedMLPModels:
    """K `MLPModel`s with equal shapes (same observation groups, hidden sizes, activation, normalisation,
    Gaussian head or none) evaluated together.

    Attributes:
        models: The members' models, in member order.
        obs_groups: The observation groups every model reads (concatenated in this order).
    """

    def __init__(self, models: Sequence[MLPModel]) -> None:
        """Check that the models can be batched; nothing is copied."""
        if not models:
            raise ValueError("BatchedMLPModels needs at least one model")
        self.models = list(models)
        first = self.models[0]
        self.obs_groups = list(first.obs_groups)
        self.layers = list(first.mlp)
        for k, model in enumerate(self.models[1:], start=1):
            shapes = [tuple(p.shape) for p in model.parameters()]
            if shapes != [tuple(p.shape) for p in first.parameters()] or list(model.obs_groups) != self.obs_groups:
                raise ValueError(f"model {k} differs in shape or observation groups from model 0")
            if model.obs_normalization != first.obs_normalization:
                raise ValueError(f"model {k} differs from model 0 in obs_normalization")
        self.linear = [i for i, layer in enumerate(self.layers) if isinstance(layer, nn.Linear)]
        self.normalized = bool(first.obs_normalization)
        self.gaussian = first.distribution is not None
        if self.gaussian:
            dist = first.distribution
            if getattr(dist, "std_type", None) != "scalar" or not hasattr(dist, "std_param"):
                raise ValueError("a batched actor needs rsl-rl's Gaussian head with a scalar std parameter")
            self.std_range = tuple(dist.std_range)

    @property
    def num_models(self) -> int:
        """K."""
        return len(self.models)

    def parameters_of(self, k: int) -> list[nn.Parameter]:
        """Member k's parameters in the order its optimiser lists them (`model.parameters()`)."""
        return list(self.models[k].parameters())

    def inputs(self, obs: TensorDict, k: int | None = None) -> torch.Tensor:
        """The concatenated observation groups, split by member: (K·N, ...) → (K, N, D)."""
        x = torch.cat([obs[g] for g in self.obs_groups], dim=-1)
        return x.view(self.num_models, -1, x.shape[-1])

    def stacked_weights(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight (K, out, in), bias (K, out)) of each linear layer, stacked from the members' parameters."""
        return [(torch.stack([m.mlp[i].weight for m in self.models]), torch.stack([m.mlp[i].bias for m in self.models]))
                for i in self.linear]

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Each member's observation normaliser, (x − mean) / (std + eps) as rsl-rl's. Shape: (K, B, D)."""
        if not self.normalized:
            return x
        mean = torch.stack([m.obs_normalizer._mean for m in self.models])  # (K, 1, D)
        std = torch.stack([m.obs_normalizer._std for m in self.models])
        return (x - mean) / (std + self.models[0].obs_normalizer.eps)

    def mlp(self, x: torch.Tensor, weights: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> torch.Tensor:
        """The members' MLPs on their own inputs: (K, B, in) → (K, B, out). `weights`: from
        `stacked_weights` (stacked here when not given).
        """
        weights = self.stacked_weights() if weights is None else weights
        linear = iter(weights)
        for layer in self.layers:
            if isinstance(layer, nn.Linear):
                w, b = next(linear)
                x = BatchedLinear.apply(x, w, b)  # x Wᵀ + b, as F.linear
            else:
                x = layer(x)  # the activation: element-wise, the same module for every member
        return x

    def std(self) -> torch.Tensor:
        """The Gaussian heads' standard deviations, clamped as rsl-rl's. Shape: (K, 1, actions)."""
        std = torch.stack([m.distribution.std_param for m in self.models])
        return std.clamp(self.std_range[0], self.std_range[1]).unsqueeze(1)

    def forward(self, x: torch.Tensor, weights: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> torch.Tensor:
        """Normaliser and MLP: the models' outputs (a Gaussian head's mean). Shape: (K, B, out)."""
        return self.mlp(self.normalize(x), weights)

    def distribution(self, mean: torch.Tensor) -> Normal:
        """The members' action distributions for the means `mean` (K, B, actions), as rsl-rl's
        `GaussianDistribution.update` builds them (torch broadcasts the std over the batch).
        """
        return Normal(mean, self.std(), validate_args=False)  # no host-side argument checks


def sample(dist: Normal, generators: Sequence[torch.Generator]) -> torch.Tensor:
    """One action per row, member k's noise drawn from `generators[k]`: loc + scale · ε, the numbers
    rsl-rl's (and SyncFreeGaussianDistribution's) draw gives a lone run whose generator is in that state.
    Shape: (K, N, actions).
    """
    loc = dist.loc
    noise = torch.stack([torch.randn(loc.shape[1:], generator=g, device=loc.device, dtype=loc.dtype)
                         for g in generators])
    return loc + dist.scale * noise
