"""One PPO for K members: one rollout storage, one update, per-member losses, KL, learning rates and clipping.

The arithmetic is `racelab.train.ppo.SyncFreePPO`'s (rsl-rl-lib 5.x PPO, tested against it step for step)
written over a leading member axis: storage tensors are (K, T, N, ...), losses (K,), learning rates (K,).
Every per-member knob that a lone run reads as a Python float (clip, γ, λ, value-loss and entropy
coefficients, desired KL) is a float32 tensor here, made from the same double on the host, so the
float32 operations are the same ones. Where a reduction over a member's data could take another
summation order when batched (the advantage normalisation over the whole rollout), it runs per member.

- Mini-batches: each member draws its own `randperm` of its T·N samples from its own generator (a lone
  run's generator, see `racelab.train.population.trainer`), then takes the same consecutive slices as
  rsl-rl's `mini_batch_generator`. rsl-rl's actor forward in the update also samples an (unused) action per
  mini-batch row; the members draw the same numbers, so their generators stay in step with a lone run's.
- Gradients: one backward of the sum of the K losses (∂Σ/∂loss_k = 1, so each member's gradients are its
  lone ones), then `clip_grad_norm_` on each member's actor and critic with its own max_grad_norm.
- Adam: one `torch.optim.Adam` with one parameter group per member (actor then critic parameters, as
  SyncFreePPO lists them), each group's learning rate a view of the (K,) learning-rate tensor that the
  adaptive rule updates on the device. A fused Adam updates each element independently, so grouping the
  members changes none of their numbers.
- A failed or pruned member (NaN observations, non-finite rewards or losses; a search's pruning):
  `stop(k)` removes its group from the optimiser and its loss from the sum; it stops learning and its
  rollout actions are zero from then on. The other members go on unchanged.
- CUDA: with `capture=True` on a CUDA device the mini-batch step (gather, forward, losses, backward,
  clipping, Adam) is captured once in a CUDA graph and replayed, as `GraphedPPO` does for a lone run:
  capturable Adam, tensor learning rates, the storage at fixed addresses, the indices copied into a
  static buffer, the members' generators registered with the graph, nothing read back to the host inside
  the step. On the CPU the same step runs eagerly; the CPU tests do not exercise the captured path.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn as nn
from tensordict import TensorDict
from torch.distributions import Normal, kl_divergence

from racelab.config import PPOConfig
from racelab.train.population.batched_policy import BatchedMLPModels, sample
from racelab.train.ppo import NAN_OBSERVATIONS, NAN_REWARDS  # a member fails with a lone run's reasons


@dataclass
class MemberUpdate:
    """What one update gives for one member (a lone run's `update()` return and its learning rate)."""

    losses: dict[str, float]  # value, surrogate, entropy: means over the update's mini-batch steps
    learning_rate: float  # after the update
    action_std: float  # mean std of the last mini-batch's distribution, as the runner logs it
    error: str | None  # why the member failed in this iteration, else None


def _f32(values: Sequence[float], device) -> torch.Tensor:
    """Host doubles → float32 device tensor: the cast torch applies to a Python float in a float32 op."""
    return torch.tensor([float(v) for v in values], dtype=torch.float32, device=device)


def _adam(groups: list[dict], capturable: bool) -> torch.optim.Adam:
    """Adam over `groups` with tensor learning rates: fused where torch has it for the device, else the
    capturable multi-tensor version (the pair SyncFreePPO picks from).
    """
    try:
        return torch.optim.Adam(groups, lr=groups[0]["lr"], fused=True, capturable=capturable)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(groups, lr=groups[0]["lr"], foreach=True, capturable=True)


class BatchedPPO:
    """PPO of K members on one rollout of K·N environments (see the module docstring).

    Attributes:
        actor, critic: The members' models as batched networks.
        learning_rates: Shape: (K,), on the device; group k of the optimiser reads element k.
        active: Host flags, False for members that failed.
    """

    WARMUP_STEPS = 2  # eager steps before the capture (Adam's state, autograd's streams), as GraphedPPO

    def __init__(self, actor: BatchedMLPModels, critic: BatchedMLPModels, ppo: Sequence[PPOConfig], *,
                 obs: TensorDict, num_steps: int, generators: Sequence[torch.Generator], device: str | torch.device,
                 capture: bool = False) -> None:
        """`ppo`: each member's PPO configuration (the shared keys already checked equal); `obs`: the
        first observations of all K·N environments (shapes only); `generators`: each member's generator on
        `device` (action noise and mini-batch permutations).
        """
        k = actor.num_models
        if len(ppo) != k or len(generators) != k or critic.num_models != k:
            raise ValueError(f"{k} actors but {critic.num_models} critics, {len(ppo)} PPO configs and "
                             f"{len(generators)} generators")
        self.actor, self.critic, self.generators = actor, critic, list(generators)
        self.device = torch.device(device)
        self.num_members, self.num_steps = k, num_steps
        self.num_envs = obs.batch_size[0] // k  # N per member
        self.num_learning_epochs = ppo[0].num_learning_epochs
        self.num_mini_batches = ppo[0].num_mini_batches
        dev = self.device
        self.gamma = _f32([p.gamma for p in ppo], dev)
        self.lam = _f32([p.lam for p in ppo], dev)
        clip = [p.clip_param for p in ppo]
        self.clip = _f32(clip, dev)
        self.ratio_low, self.ratio_high = _f32([1.0 - c for c in clip], dev), _f32([1.0 + c for c in clip], dev)
        self.value_loss_coef = _f32([p.value_loss_coef for p in ppo], dev)
        self.entropy_coef = _f32([p.entropy_coef for p in ppo], dev)
        self.kl_high = _f32([p.desired_kl * 2.0 for p in ppo], dev)
        self.kl_low = _f32([p.desired_kl / 2.0 for p in ppo], dev)
        self.adaptive = torch.tensor([p.schedule == "adaptive" for p in ppo], device=dev)
        self.max_grad_norm = [float(p.max_grad_norm) for p in ppo]
        self.learning_rates = _f32([p.learning_rate for p in ppo], dev)
        self.active = [True] * k
        self._active = torch.ones(k, dtype=torch.bool, device=dev)
        self._capture = capture and self.device.type == "cuda"
        self.groups = [{"params": actor.parameters_of(j) + critic.parameters_of(j), "lr": self.learning_rates[j]}
                       for j in range(k)]
        self.optimizer = _adam(self.groups, capturable=self._capture)

        t, n = num_steps, self.num_envs

        def zeros(*shape, dtype=torch.float32) -> torch.Tensor:
            return torch.zeros(k, t, n, *shape, dtype=dtype, device=dev)

        num_actions = actor.models[0].distribution.output_dim
        self.observations = {g: zeros(v.shape[-1], dtype=v.dtype) for g, v in obs.items()}
        self.actions, self.mu, self.sigma = zeros(num_actions), zeros(num_actions), zeros(num_actions)
        self.rewards, self.values, self.actions_log_prob = zeros(1), zeros(1), zeros(1)
        self.returns, self.advantages = zeros(1), zeros(1)
        self.dones = zeros(1, dtype=torch.uint8)
        self.step = 0
        self._nan = torch.zeros(k, 2, dtype=torch.bool, device=dev)  # observations, rewards
        self._sums = torch.zeros(k, 3, device=dev)  # value loss, surrogate loss, entropy of an update
        self._last_std = torch.zeros(k, device=dev)
        self._rollout_weights: tuple[list, list] | None = None
        self._last_values: torch.Tensor | None = None
        # CUDA graph state
        self._graph = None
        self._stream = None
        self._idx: torch.Tensor | None = None
        self._warmup_left = self.WARMUP_STEPS
        self._captured_buffers: list[tuple[nn.Module, str, torch.Tensor]] = []

    # ------------------------------------------------------------------ rollout
    def begin_rollout(self) -> None:
        """Stack the members' weights once for this rollout's forwards (they do not change during it)."""
        with torch.no_grad():
            self._rollout_weights = (self.actor.stacked_weights(), self.critic.stacked_weights())

    def act(self, obs: TensorDict) -> torch.Tensor:
        """Sample every member's actions and record the transition. Returns: (K·N, actions)."""
        if self._rollout_weights is None:
            self.begin_rollout()
        aw, cw = self._rollout_weights
        mean = self.actor.forward(self.actor.inputs(obs), aw)
        dist = self.actor.distribution(mean)
        actions = torch.where(self._active[:, None, None], sample(dist, self.generators), 0.0)
        values = self.critic.forward(self.critic.inputs(obs), cw)
        s = self.step
        for g, buf in self.observations.items():
            buf[:, s].copy_(obs[g].view(self.num_members, self.num_envs, -1))
        self.actions[:, s].copy_(actions)
        self.values[:, s].copy_(values)
        self.actions_log_prob[:, s, :, 0].copy_(dist.log_prob(actions).sum(dim=-1))
        self.mu[:, s].copy_(dist.loc)
        self.sigma[:, s].copy_(dist.scale)
        return actions.reshape(-1, actions.shape[-1])

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> None:
        """Record rewards and dones, bootstrapping time-outs (r += γ·V), and flag NaN observations and
        non-finite rewards per member.
        """
        k, n, s = self.num_members, self.num_envs, self.step
        for tensor in obs.values():
            self._nan[:, 0] |= torch.isnan(tensor.view(k, n, -1)).flatten(1).any(dim=1)
        r = rewards.view(k, n)
        self._nan[:, 1] |= ~torch.isfinite(r).all(dim=1)
        r = r.clone()
        if "time_outs" in extras:
            r += self.gamma[:, None] * torch.squeeze(self.values[:, s] * extras["time_outs"].view(k, n, 1), -1)
        self.rewards[:, s, :, 0].copy_(r)
        self.dones[:, s, :, 0].copy_(dones.view(k, n))
        self.step += 1

    def compute_returns(self, obs: TensorDict) -> None:
        """GAE returns and advantages (rsl-rl's recursion), advantages normalised per member."""
        cw = self._rollout_weights[1] if self._rollout_weights is not None else None
        last_values = self.critic.forward(self.critic.inputs(obs), cw)
        gamma, lam = self.gamma[:, None, None], self.lam[:, None, None]
        advantage = 0
        for step in reversed(range(self.num_steps)):
            next_values = last_values if step == self.num_steps - 1 else self.values[:, step + 1]
            not_terminal = 1.0 - self.dones[:, step].float()
            # δ_t = r_t + γ V(s_{t+1}) − V(s_t);  A_t = δ_t + γ λ A_{t+1};  R_t = A_t + V(s_t)
            delta = self.rewards[:, step] + not_terminal * gamma * next_values - self.values[:, step]
            advantage = delta + not_terminal * gamma * lam * advantage
            self.returns[:, step].copy_(advantage + self.values[:, step])
        self.advantages.copy_(self.returns - self.values)
        for j in range(self.num_members):  # one member's whole rollout: the reduction a lone run does
            a = self.advantages[j]
            a.copy_((a - a.mean()) / (a.std() + 1e-8))
        self._rollout_weights = None

    # ------------------------------------------------------------------ update
    def _batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """The mini-batch of each member at its indices `idx` (K, B) into its T·N samples."""
        rows = torch.arange(self.num_members, device=self.device)[:, None]

        def take(buf: torch.Tensor) -> torch.Tensor:
            return buf.flatten(1, 2)[rows, idx]

        obs = TensorDict({g: take(v) for g, v in self.observations.items()},
                         batch_size=[self.num_members, idx.shape[1]], device=self.device)
        return {"obs": obs, "actions": take(self.actions), "values": take(self.values),
                "returns": take(self.returns), "advantages": take(self.advantages),
                "old_log_prob": take(self.actions_log_prob), "mu": take(self.mu), "sigma": take(self.sigma)}

    def _adapt_learning_rates(self, kl_mean: torch.Tensor) -> None:
        """rsl-rl's rule per member (÷1.5 above 2·KL*, ×1.5 below KL*/2 when KL > 0, in [1e-5, 1e-2]),
        for the members with the adaptive schedule.
        """
        lr = self.learning_rates
        down = torch.clamp(lr / 1.5, min=1e-5)
        up = torch.clamp(lr * 1.5, max=1e-2)
        new = torch.where(kl_mean > self.kl_high, down,
                          torch.where((kl_mean < self.kl_low) & (kl_mean > 0.0), up, lr))
        lr.copy_(torch.where(self.adaptive & self._active, new, lr))

    def _mini_batch_step(self, idx: torch.Tensor) -> None:
        """One PPO step of every member on its mini-batch `idx` (SyncFreePPO._mini_batch_step per member)."""
        batch = self._batch(idx)
        mean = self.actor.forward(self.actor.inputs(batch["obs"]))
        dist = self.actor.distribution(mean)
        # rsl-rl's actor forward with stochastic_output samples an action it does not use: the same draw
        # here keeps each member's generator where a lone run's is.
        sample(dist, self.generators)
        log_prob = dist.log_prob(batch["actions"]).sum(dim=-1)  # (K, B)
        values = self.critic.forward(self.critic.inputs(batch["obs"]))  # (K, B, 1)
        entropy = dist.entropy().sum(dim=-1)
        with torch.no_grad():
            old = Normal(batch["mu"], batch["sigma"], validate_args=False)  # no host-side argument checks
            kl = kl_divergence(old, Normal(dist.loc, dist.scale, validate_args=False)).sum(dim=-1)
            self._adapt_learning_rates(torch.mean(kl, dim=1))

        ratio = torch.exp(log_prob - torch.squeeze(batch["old_log_prob"], -1))
        advantages = torch.squeeze(batch["advantages"], -1)
        surrogate = -advantages * ratio
        surrogate_clipped = -advantages * torch.clamp(ratio, self.ratio_low[:, None], self.ratio_high[:, None])
        surrogate_loss = torch.max(surrogate, surrogate_clipped).mean(dim=1)

        old_values, returns, clip = batch["values"], batch["returns"], self.clip[:, None, None]
        value_clipped = old_values + (values - old_values).clamp(-clip, clip)
        value_losses = (values - returns).pow(2)
        value_losses_clipped = (value_clipped - returns).pow(2)
        value_loss = torch.max(value_losses, value_losses_clipped).mean(dim=(1, 2))

        entropy_mean = entropy.mean(dim=1)
        loss = surrogate_loss + self.value_loss_coef * value_loss - self.entropy_coef * entropy_mean

        self.optimizer.zero_grad()
        torch.where(self._active, loss, 0.0).sum().backward()
        for j in range(self.num_members):
            if self.active[j]:
                nn.utils.clip_grad_norm_(self.actor.parameters_of(j), self.max_grad_norm[j])
                nn.utils.clip_grad_norm_(self.critic.parameters_of(j), self.max_grad_norm[j])
        self.optimizer.step()
        self._sums += torch.stack([value_loss.detach(), surrogate_loss.detach(), entropy_mean.detach()], dim=1)
        self._last_std.copy_(dist.scale.detach().flatten(1).mean(dim=1))

    def update(self) -> list[MemberUpdate]:
        """All epochs over every member's shuffled mini-batches; one read-back for all members."""
        self._sums.zero_()
        t, n, m = self.num_steps, self.num_envs, self.num_mini_batches
        size = t * n
        if self._capture:
            self._graphed_mini_batches(size)
        else:
            indices = torch.stack([torch.randperm(size, device=self.device, generator=g) for g in self.generators])
            for _ in range(self.num_learning_epochs):
                for i in range(m):
                    self._mini_batch_step(indices[:, i * size // m:(i + 1) * size // m])
        self._update_normalizers()
        num_updates = self.num_learning_epochs * m
        host = torch.cat([(self._sums / num_updates).flatten(), self.learning_rates, self._last_std,
                          self._nan.flatten().float()]).cpu()
        self._nan.zero_()
        self.step = 0
        k = self.num_members
        sums, lrs, stds, nan = host[:3 * k].view(k, 3), host[3 * k:4 * k], host[4 * k:5 * k], host[5 * k:].view(k, 2)
        out = []
        for j in range(k):
            losses = {"value": float(sums[j, 0]), "surrogate": float(sums[j, 1]), "entropy": float(sums[j, 2])}
            error = None
            if self.active[j]:
                if nan[j, 0]:
                    error = NAN_OBSERVATIONS
                elif nan[j, 1]:
                    error = NAN_REWARDS
                elif not all(torch.isfinite(sums[j])):
                    error = ("the PPO losses are not finite (" + ", ".join(f"{key} {v:g}" for key, v in losses.items())
                             + "): the weights have diverged")
            out.append(MemberUpdate(losses, float(lrs[j]), float(stds[j]), error))
        return out

    def _update_normalizers(self) -> None:
        """Each member's observation normalisers from its own rollout (a lone run's update)."""
        if not (self.actor.normalized or self.critic.normalized):
            return
        for j in range(self.num_members):
            obs = TensorDict({g: v[j].flatten(0, 1) for g, v in self.observations.items()},
                             batch_size=[self.num_steps * self.num_envs], device=self.device)
            self.actor.models[j].update_normalization(obs)
            self.critic.models[j].update_normalization(obs)
        # rsl-rl's normaliser assigns a new `_std` tensor: a captured graph reads the old address.
        for module, name, captured in self._captured_buffers:
            current = module._buffers[name]
            if current is not captured:
                captured.copy_(current)
                module._buffers[name] = captured

    def stop(self, k: int) -> None:
        """Member k stops learning (failed or pruned): its parameter group leaves the optimiser and its loss
        the sum.
        """
        if not self.active[k]:
            return
        self.active[k] = False
        self._active[k] = False
        group = self.groups[k]
        self.optimizer.param_groups = [g for g in self.optimizer.param_groups if g is not group]
        for p in group["params"]:
            self.optimizer.state.pop(p, None)
            p.grad = None
        self._drop_graph()

    # ------------------------------------------------------------------ CUDA graph
    def _graphed_mini_batches(self, size: int) -> None:
        """GraphedPPO's loop: one permutation per member of M·B samples, consecutive slices of B, each step
        replayed from one captured graph.
        """
        m = self.num_mini_batches
        mini = size // m
        if self._idx is None:
            self._idx = torch.empty(self.num_members, mini, dtype=torch.long, device=self.device)
        indices = torch.stack([torch.randperm(m * mini, device=self.device, generator=g) for g in self.generators])
        for _ in range(self.num_learning_epochs):
            for i in range(m):
                self._idx.copy_(indices[:, i * mini:(i + 1) * mini])
                self._graphed_step()

    def _graphed_step(self) -> None:
        if self._graph is not None:
            self._graph.replay()
            return
        main = torch.cuda.current_stream(self.device)
        if self._stream is None:
            self._stream = torch.cuda.Stream(self.device)
        self._stream.wait_stream(main)
        if self._warmup_left > 0:
            self._warmup_left -= 1
            with torch.cuda.stream(self._stream), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="This instance was constructed with capturable=True")
                self._mini_batch_step(self._idx)
            main.wait_stream(self._stream)
            return
        graph = torch.cuda.CUDAGraph()
        for generator in self.generators:  # the members' own generators advance inside the graph too
            graph.register_generator_state(generator)
        self.optimizer.zero_grad(set_to_none=True)  # the captured backward allocates the gradients in its pool
        try:
            with torch.cuda.graph(graph, stream=self._stream):
                self._mini_batch_step(self._idx)
        except RuntimeError as err:
            raise RuntimeError("capturing the population's PPO mini-batch step in a CUDA graph failed (see above); "
                               "train the population without capture (ppo.update: sync_free)") from err
        self._graph = graph
        self._captured_buffers = [(module, name, buf) for net in (self.actor, self.critic) for model in net.models
                                  for module in model.modules() for name, buf in module._buffers.items()
                                  if buf is not None]
        graph.replay()

    def _drop_graph(self) -> None:
        self._graph = None
        self._captured_buffers = []
        self._warmup_left = self.WARMUP_STEPS

    # ------------------------------------------------------------------ checkpoints
    def member_optimizer_state(self, k: int) -> dict:
        """Member k's Adam state as a lone run's `optimizer.state_dict()` (one group, parameters 0…P−1)."""
        group = self.groups[k]
        state = {i: {key: v.clone() if torch.is_tensor(v) else v for key, v in self.optimizer.state[p].items()}
                 for i, p in enumerate(group["params"]) if p in self.optimizer.state}
        packed = {key: v for key, v in group.items() if key != "params"}
        packed["lr"] = group["lr"].detach().clone()
        packed["params"] = list(range(len(group["params"])))
        return {"state": state, "param_groups": [packed]}

    def load_member_optimizer_state(self, k: int, saved: dict) -> None:
        """Member k's Adam state and learning rate from a lone run's (or a member's) checkpoint."""
        group = self.groups[k]
        params = group["params"]
        groups = saved["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(params):
            raise ValueError(f"the optimiser state has {sum(len(g['params']) for g in groups)} parameters in "
                             f"{len(groups)} groups; member {k} has {len(params)} in one")
        step_on_device = bool(group.get("fused") or group.get("capturable"))
        for i, p in zip(groups[0]["params"], params, strict=True):
            if i not in saved["state"]:
                continue
            entry = {}
            for key, v in saved["state"][i].items():
                if key == "step":
                    v = torch.as_tensor(v, dtype=torch.float32)
                    entry[key] = v.to(p.device) if step_on_device else v.cpu()
                else:
                    entry[key] = v.to(device=p.device, dtype=p.dtype)
            self.optimizer.state[p] = entry
        self.learning_rates[k] = float(groups[0]["lr"])
        self._drop_graph()
