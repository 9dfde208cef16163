"""rsl-rl-lib's PPO with an update loop that never waits for the GPU.

`rsl_rl.algorithms.PPO.update` reads five numbers back to the host per mini-batch (the KL for the adaptive
learning rate and four losses for the log) and the runner's NaN check reads four more per environment
step. Each read is a full device synchronisation, and with networks this small (a 128-128 actor) the GPU
then spends most of an iteration idle while the host launches the next kernels. `SyncFreePPO` is the same
algorithm (same storage, models, mini-batches, losses, clipping and adaptive-learning-rate rule; a test
checks it against rsl-rl's update step for step) with the bookkeeping kept on the device:

- the learning rate is a device tensor that the fused Adam step reads, and the adaptive rule updates it
  with `torch.where` instead of a Python `if` on `kl_mean`;
- the losses are summed as tensors and read back once per update, together with the learning rate;
- the NaN check of observations and rewards is an on-device flag, read with the losses once per iteration
  (`check_for_nan` of the runner is switched off when this class is used), raising the same error;
- actions are sampled by `SyncFreeGaussianDistribution`: torch's `normal(mean, std)` checks `std >= 0`
  with a host read at every call (each rollout step and each mini-batch); the same draw written as
  `mean + std * randn_like(mean)` gives bit-identical samples from the same generator state, unchecked
  (rsl-rl's distribution clamps std to at least 1e-6 anyway).

Select it with `ppo.update: sync_free`, or keep rsl-rl's own loop with `ppo.update: rsl_rl`. The default,
`ppo.update: cuda_graph`, is `GraphedPPO` below: this update with each mini-batch step replayed from one
captured CUDA graph.

`critic_precision="bfloat16"` (`ppo.critic_precision`) runs the critic's hidden layers in the update under
bfloat16 autocast, its output layer in float32 (values of order 100 against a value clip of 0.2: a bfloat16
output would round by more than the clip window). The actor, the rollout and everything the PPO ratio and KL
read stay float32, so the actor's step is the same as without it. What it is for: on a CPU the update is
most of an iteration and the 512-256-128-128 critic most of the update; with AMX or AVX512-BF16 its
products run ~3x faster (docs/PERFORMANCE.md).
"""

from __future__ import annotations

import warnings
from itertools import chain

import torch
import torch.nn as nn
from rsl_rl.algorithms import PPO
from rsl_rl.modules.distribution import GaussianDistribution
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

#: Why a run fails when its rollout held NaN observations or non-finite rewards (rsl-rl's words for NaN).
NAN_OBSERVATIONS = ("The observations returned by the environment contain NaN values. This usually indicates a "
                    "bug in the environment's step() or reset() function.")
NAN_REWARDS = ("The rewards returned by the environment contain NaN or infinite values. This usually indicates a "
               "bug in the environment's reward computation.")


class SyncFreeGaussianDistribution(GaussianDistribution):
    """rsl-rl's Gaussian action distribution, sampled without torch.normal's host-side `std >= 0` check."""

    def sample(self) -> torch.Tensor:
        """One draw per row: the same numbers torch.normal(mean, std) gives from this generator state."""
        d = self._distribution
        with torch.no_grad():
            return d.loc + d.scale * torch.randn_like(d.loc)


def _adam(params: list, lr: torch.Tensor, capturable: bool = False) -> torch.optim.Adam:
    """Adam that takes its learning rate from a tensor on the parameters' device: one fused kernel where
    torch has it for the device, else the capturable multi-tensor version (which also accepts a tensor lr).
    `capturable` marks it safe to step inside a CUDA graph (same arithmetic).
    """
    try:
        return torch.optim.Adam(params, lr=lr, fused=True, capturable=capturable)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True, capturable=True)


# How an Adam instance steps (not what it learned): kept when a checkpoint from another update loop loads.
_ADAM_IMPLEMENTATION = ("fused", "foreach", "capturable", "differentiable")


class SyncFreePPO(PPO):
    """`rsl_rl.algorithms.PPO` whose `update` and per-step NaN check do not synchronise with the device."""

    def __init__(self, actor, critic, storage, *, learning_rate: float = 0.001, optimizer: str = "adam",
                 rnd_cfg: dict | None = None, symmetry_cfg: dict | None = None,
                 multi_gpu_cfg: dict | None = None, critic_precision: str = "float32", **kwargs) -> None:
        if rnd_cfg or symmetry_cfg or multi_gpu_cfg:
            raise ValueError("SyncFreePPO supports neither RND, symmetry nor multi-GPU training; "
                             "use ppo.update: rsl_rl for those")
        if optimizer != "adam":
            raise ValueError(f"SyncFreePPO uses Adam; got optimizer={optimizer!r} (use ppo.update: rsl_rl)")
        super().__init__(actor, critic, storage, learning_rate=learning_rate, optimizer=optimizer, **kwargs)
        if self.actor.is_recurrent or self.critic.is_recurrent:
            raise ValueError("SyncFreePPO supports feed-forward models only; use ppo.update: rsl_rl")
        if critic_precision not in ("float32", "bfloat16"):
            raise ValueError(f"critic_precision must be 'float32' or 'bfloat16', got {critic_precision!r}")
        self._critic_bf16 = critic_precision == "bfloat16"
        if self._critic_bf16 and not (isinstance(self.critic.mlp, nn.Sequential) and len(self.critic.mlp) > 1
                                      and isinstance(self.critic.mlp[-1], nn.Linear)):
            raise ValueError("critic_precision bfloat16 needs an MLP critic that ends in a linear layer")
        self._lr = torch.tensor(float(learning_rate), dtype=torch.float32, device=self.device)
        self.optimizer = _adam(list(chain(self.actor.parameters(), self.critic.parameters())), self._lr,
                               capturable=self._captures_graphs())
        self._nan_in = torch.zeros(2, dtype=torch.bool, device=self.device)  # observations, rewards
        self._sums = torch.zeros(3, device=self.device)  # value loss, surrogate loss, entropy of an update
        # 1 while the actor learns; 0 while it is held (`hold_actor`): a device tensor, so a captured graph
        # reads it too. Multiplying by 1.0 is exact, so the update is bit-identical to rsl-rl's otherwise.
        self._actor_loss_scale = torch.ones((), device=self.device)
        # False while the actor is held: the new critic then fits the returns without rsl-rl's value clipping
        # (`_mini_batch_step`). A device flag for the same reason; `torch.where` picks exactly either loss.
        self._clip_value_loss = torch.ones((), dtype=torch.bool, device=self.device)
        self._held_updates = 0
        self._release_lr = float(learning_rate)  # set by hold_actor

    def hold_actor(self, updates: int, release_lr: float, critic_lr: float | None = None) -> None:
        """Train only the critic for the next `updates` updates (at `critic_lr`, else at the current rate),
        then release the actor at `release_lr`.

        For a run started from an actor alone (a committed policy.pt, `trainer.fork_run`): its critic is new,
        and advantages from an untrained value function would push a converged actor off its line. While held,
        the actor's loss terms are scaled by 0: its gradients are exactly zero, so Adam (whose moments for it
        are zeroed here and stay zero) leaves it unchanged, and the learning rate stays fixed (the KL-adaptive
        rule reads a KL of a policy that does not move). While held, the value loss is not clipped: rsl-rl's
        clipped loss lets a prediction move at most clip_param (0.2) from the rollout's per update, a trust
        region for a critic that already fits, but a throttle for a new one whose errors are tens of reward
        units. On release, the actor's Adam state is zeroed, as if it had not been stepped, the learning rate
        set to `release_lr` (the source run's last) and the value clipping restored. `critic_lr`: the rate the
        held updates train the critic at (a new critic fits faster at a small rate such as the one the actor
        resumes with than at ppo.learning_rate).
        """
        if critic_lr is not None and not critic_lr > 0:
            raise ValueError(f"critic_lr must be positive; got {critic_lr}")
        self._held_updates = max(int(updates), 0)
        self._release_lr = float(release_lr)
        if self._held_updates:
            # A checkpoint's Adam moments would go on moving the actor with zero gradients.
            self._zero_actor_moments()
            if critic_lr is not None:
                self._lr.fill_(float(critic_lr))
        self._actor_loss_scale.fill_(0.0 if self._held_updates else 1.0)
        self._clip_value_loss.fill_(not self._held_updates)

    @property
    def actor_held(self) -> bool:
        """Whether the next update leaves the actor unchanged (`hold_actor`)."""
        return self._held_updates > 0

    def _zero_actor_moments(self) -> None:
        for param in self.actor.parameters():
            for value in self.optimizer.state.get(param, {}).values():
                if torch.is_tensor(value):
                    value.zero_()  # exp_avg, exp_avg_sq and the step count, in place (a graph may hold them)

    def _release_actor(self) -> None:
        self._actor_loss_scale.fill_(1.0)
        self._clip_value_loss.fill_(True)
        self._zero_actor_moments()
        self._lr.fill_(self._release_lr)  # `learning_rate` (the log's) follows at the next update
        self._after_actor_release()

    def _after_actor_release(self) -> None:
        """Hook for GraphedPPO (its captured step was made with the adaptive rule off)."""

    def _captures_graphs(self) -> bool:
        """Whether the mini-batch step runs inside a CUDA graph (GraphedPPO on a CUDA device)."""
        return False

    def process_env_step(self, obs, rewards, dones, extras) -> None:
        """rsl-rl's step bookkeeping, plus the on-device flags of NaN observations and non-finite rewards (an
        infinite reward makes every return and loss after it NaN).
        """
        for tensor in obs.values():
            self._nan_in[0] |= torch.isnan(tensor).any()
        self._nan_in[1] |= ~torch.isfinite(rewards).all()
        super().process_env_step(obs, rewards, dones, extras)

    def _adapt_learning_rate(self, kl_mean: torch.Tensor) -> None:
        """rsl-rl's adaptive rule (÷1.5 above 2·KL*, ×1.5 below KL*/2 when KL > 0, kept in [1e-5, 1e-2])."""
        lr = self._lr
        down = torch.clamp(lr / 1.5, min=1e-5)
        up = torch.clamp(lr * 1.5, max=1e-2)
        new = torch.where(kl_mean > self.desired_kl * 2.0, down,
                          torch.where((kl_mean < self.desired_kl / 2.0) & (kl_mean > 0.0), up, lr))
        lr.copy_(new)

    def _mini_batch_step(self, batch: RolloutStorage.Batch, adaptive: bool) -> None:
        """One PPO step on one mini-batch (rsl-rl's losses, clipping and learning-rate rule), losses summed
        into `self._sums`. Nothing in it reads back to the host, so `GraphedPPO` can capture it.
        """
        if self.normalize_advantage_per_mini_batch:
            with torch.no_grad():
                batch.advantages = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
        with torch.amp.autocast(device_type=torch.device(self.device).type, enabled=self.use_mixed_precision,
                                dtype=torch.bfloat16):
            self.actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0],
                       stochastic_output=True)
            actions_log_prob = self.actor.get_output_log_prob(batch.actions)
            values = self._critic_values(batch)
            distribution_params = self.actor.output_distribution_params
            entropy = self.actor.output_entropy

            if adaptive:
                with torch.no_grad():
                    kl = self.actor.get_kl_divergence(batch.old_distribution_params, distribution_params)
                    self._adapt_learning_rate(torch.mean(kl))

            ratio = torch.exp(actions_log_prob - torch.squeeze(batch.old_actions_log_prob))
            advantages = torch.squeeze(batch.advantages)
            surrogate = -advantages * ratio
            surrogate_clipped = -advantages * torch.clamp(ratio, 1.0 - self.clip_param, 1.0 + self.clip_param)
            surrogate_loss = torch.max(surrogate, surrogate_clipped).mean()

            if self.use_clipped_value_loss:
                value_clipped = batch.values + (values - batch.values).clamp(-self.clip_param, self.clip_param)
                value_losses = (values - batch.returns).pow(2)
                value_losses_clipped = (value_clipped - batch.returns).pow(2)
                value_loss = torch.where(self._clip_value_loss, torch.max(value_losses, value_losses_clipped).mean(),
                                         value_losses.mean())
            else:
                value_loss = (batch.returns - values).pow(2).mean()

            entropy_mean = entropy.mean()
            scale = self._actor_loss_scale
            loss = (scale * surrogate_loss + self.value_loss_coef * value_loss
                    - scale * (self.entropy_coef * entropy_mean))

        self.optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
        nn.utils.clip_grad_norm_(self.critic.parameters(), self.max_grad_norm)
        self.optimizer.step()
        self._sums += torch.stack([value_loss.detach(), surrogate_loss.detach(), entropy_mean.detach()])

    def _critic_values(self, batch: RolloutStorage.Batch) -> torch.Tensor:
        """The critic's values of a mini-batch: its own forward, or with `critic_precision` bfloat16 the hidden
        layers under bfloat16 autocast and the output layer in float32.
        """
        if not self._critic_bf16:
            return self.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
        latent = self.critic.get_latent(batch.observations, batch.masks, batch.hidden_states[1])
        *layers, head = self.critic.mlp  # rsl-rl's MLP: slicing it would construct a new MLP, so unpack it
        device_type = torch.device(self.device).type
        # No weight-cast cache: torch's CUDA-graph notes ask for cache_enabled=False where autocast is captured
        # (GraphedPPO), and it saves nothing here, each layer running once per forward.
        with torch.amp.autocast(device_type=device_type, dtype=torch.bfloat16, cache_enabled=False):
            for layer in layers:
                latent = layer(latent)
        with torch.amp.autocast(device_type=device_type, enabled=False):
            return head(latent.float())

    def _after_normalization_update(self) -> None:
        """Hook for GraphedPPO (the observation normalisers may have replaced their buffers)."""

    def _run_mini_batches(self, adaptive: bool) -> None:
        """All epochs over rsl-rl's shuffled mini-batches of the rollout."""
        for batch in self.storage.mini_batch_generator(self.num_mini_batches, self.num_learning_epochs):
            self._mini_batch_step(batch, adaptive)

    def update(self) -> dict[str, float]:
        """rsl-rl's PPO update (same mini-batches, losses, clipping and learning-rate rule), sync-free."""
        self._sums.zero_()  # value loss, surrogate loss, entropy
        adaptive = self.desired_kl is not None and self.schedule == "adaptive" and not self.actor_held
        self._run_mini_batches(adaptive=adaptive)
        sums = self._sums

        obs = self.storage.observations.flatten(0, 1)
        self.actor.update_normalization(obs)
        self.critic.update_normalization(obs)
        self._after_normalization_update()

        num_updates = self.num_learning_epochs * self.num_mini_batches
        # The one read-back of the iteration: losses, learning rate and the NaN flags of the rollout.
        host = torch.cat([sums / num_updates, self._lr.reshape(1), self._nan_in.float()]).cpu()
        self._nan_in.zero_()
        self.storage.clear()
        if host[4]:
            raise ValueError(NAN_OBSERVATIONS)
        if host[5]:
            raise ValueError(NAN_REWARDS)
        self.learning_rate = float(host[3])
        if self._held_updates > 0:
            self._held_updates -= 1
            if self._held_updates == 0:
                self._release_actor()
        return {"value": float(host[0]), "surrogate": float(host[1]), "entropy": float(host[2])}

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        """rsl-rl's load, then the loaded learning rate back into the device tensor the optimizer reads.

        `Optimizer.load_state_dict` also takes the saved param groups' implementation flags (fused,
        capturable, ...): a checkpoint of rsl-rl's loop (plain Adam) would turn this one into a multi-tensor
        Adam that rejects a tensor learning rate on CUDA. The flags of this optimizer are kept instead, which
        also puts the loaded step counters on the device where fused and capturable Adam need them.
        """
        flags = [{k: g[k] for k in _ADAM_IMPLEMENTATION if k in g} for g in self.optimizer.param_groups]
        if (load_cfg is None or load_cfg.get("optimizer")) and "optimizer_state_dict" in loaded_dict:
            state = dict(loaded_dict["optimizer_state_dict"])
            state["param_groups"] = [{**saved, **own} for saved, own in zip(state["param_groups"], flags,
                                                                            strict=True)]
            loaded_dict = {**loaded_dict, "optimizer_state_dict": state}
        loaded = super().load(loaded_dict, load_cfg, strict)
        # A checkpoint stores the learning rate as a number (rsl-rl's own PPO wrote it): back into the tensor.
        for group in self.optimizer.param_groups:
            lr = group["lr"]
            self._lr.fill_(float(lr))
            group["lr"] = self._lr
        self.learning_rate = float(self._lr)
        return loaded


class _StaticRollout:
    """Flat copies of one rollout's training data at fixed device addresses, so that a CUDA graph can read
    each mini-batch from them: rsl-rl's storage re-creates its advantages tensor in every update.
    """

    def __init__(self, storage: RolloutStorage) -> None:
        self.obs_keys = list(storage.observations.keys())
        self.num_distribution_params = len(storage.distribution_params)
        self.tensors = {k: v.clone() for k, v in self._flat(storage).items()}

    def _flat(self, st: RolloutStorage) -> dict[str, torch.Tensor]:
        flat = {f"obs/{k}": st.observations[k].flatten(0, 1) for k in self.obs_keys}
        flat.update(actions=st.actions.flatten(0, 1), values=st.values.flatten(0, 1),
                    returns=st.returns.flatten(0, 1), advantages=st.advantages.flatten(0, 1),
                    old_actions_log_prob=st.actions_log_prob.flatten(0, 1))
        flat.update({f"dist/{i}": p.flatten(0, 1) for i, p in enumerate(st.distribution_params)})
        return flat

    def refresh(self, storage: RolloutStorage) -> None:
        """Copy this iteration's rollout in."""
        for key, source in self._flat(storage).items():
            self.tensors[key].copy_(source)

    def batch(self, idx: torch.Tensor) -> RolloutStorage.Batch:
        """The mini-batch at indices `idx`, as rsl-rl's `mini_batch_generator` builds it."""
        t = self.tensors
        obs = TensorDict({k: t[f"obs/{k}"][idx] for k in self.obs_keys}, batch_size=[idx.shape[0]],
                         device=idx.device)
        dist = tuple(t[f"dist/{i}"][idx] for i in range(self.num_distribution_params))
        return RolloutStorage.Batch(observations=obs, actions=t["actions"][idx], values=t["values"][idx],
                                    advantages=t["advantages"][idx], returns=t["returns"][idx],
                                    old_actions_log_prob=t["old_actions_log_prob"][idx],
                                    old_distribution_params=dist)


class GraphedPPO(SyncFreePPO):
    """`SyncFreePPO` whose mini-batch step (gather, forward, losses, backward, clipping, Adam) is captured once
    in a CUDA graph and replayed for every mini-batch after.

    With a 128-128 actor the step is ~1000 small kernels whose launches, not their arithmetic, set the pace
    (docs/PERFORMANCE.md): a replay launches them all in one call. Same mini-batches as rsl-rl's generator
    (one `randperm` per update from the same generator, then consecutive slices) and the same step; the
    first `WARMUP_STEPS` steps run eagerly on a side stream as CUDA graph capture requires (they initialise
    Adam's state and the autograd streams), the next one is captured and every later one is replayed.
    Learning rate, losses and the NaN flags already live on the device (SyncFreePPO), so nothing in the
    step reads back to the host. A graph reads tensors at the addresses it was captured with: the rollout is
    copied into fixed buffers, and model buffers that get replaced between updates (rsl-rl's observation
    normaliser assigns a new `_std`) are copied back into the captured ones. On a CPU device it is
    SyncFreePPO.
    """

    WARMUP_STEPS = 2

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._graph: torch.cuda.CUDAGraph | None = None
        self._rollout: _StaticRollout | None = None
        self._idx: torch.Tensor | None = None
        self._stream: torch.cuda.Stream | None = None
        self._captured_buffers: list[tuple[nn.Module, str, torch.Tensor]] = []
        self._captured_distribution = None  # the actor's torch distribution made while capturing
        self._warmup_left = self.WARMUP_STEPS

    def _captures_graphs(self) -> bool:
        return torch.device(self.device).type == "cuda"

    def _run_mini_batches(self, adaptive: bool) -> None:
        if not self._captures_graphs():
            super()._run_mini_batches(adaptive)
            return
        st = self.storage
        mini_batch_size = st.num_envs * st.num_transitions_per_env // self.num_mini_batches
        if self._rollout is None:
            self._rollout = _StaticRollout(st)
            self._idx = torch.empty(mini_batch_size, dtype=torch.long, device=self.device)
        else:
            self._rollout.refresh(st)
        # The same call as rsl-rl's mini_batch_generator: one permutation for all epochs.
        indices = torch.randperm(self.num_mini_batches * mini_batch_size, requires_grad=False, device=self.device)
        for _ in range(self.num_learning_epochs):
            for i in range(self.num_mini_batches):
                self._idx.copy_(indices[i * mini_batch_size:(i + 1) * mini_batch_size])
                self._graphed_step(adaptive)
        if self._captured_distribution is not None:
            # A replay runs no Python, so the actor still holds the rollout's distribution: hand it the one
            # the graph rewrites, as an eager update would leave it (the runner logs its std).
            self.actor.distribution._distribution = self._captured_distribution

    def _graphed_step(self, adaptive: bool) -> None:
        if self._graph is not None:
            self._graph.replay()
            return
        # Warm-up and capture on one side stream: autograd runs each parameter's gradient accumulation on
        # the stream where that parameter's node was made, and the captured backward must not touch another.
        main = torch.cuda.current_stream(self.device)
        if self._stream is None:
            self._stream = torch.cuda.Stream(self.device)
        self._stream.wait_stream(main)
        if self._warmup_left > 0:
            self._warmup_left -= 1
            with torch.cuda.stream(self._stream), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="This instance was constructed with capturable=True")
                self._mini_batch_step(self._rollout.batch(self._idx), adaptive)
            main.wait_stream(self._stream)
            return
        graph = torch.cuda.CUDAGraph()
        self.optimizer.zero_grad(set_to_none=True)  # the captured backward allocates the gradients in its pool
        try:
            with torch.cuda.graph(graph, stream=self._stream):
                self._mini_batch_step(self._rollout.batch(self._idx), adaptive)
        except RuntimeError as err:
            raise RuntimeError("capturing the PPO mini-batch step in a CUDA graph failed (see above); "
                               "train with ppo.update: sync_free instead") from err
        self._graph = graph
        # The graph reads the models' buffers at these addresses; rsl-rl's observation normaliser assigns a
        # new `_std` tensor in every update, so its values are copied back here (_after_normalization_update).
        self._captured_buffers = [(module, name, buf) for model in (self.actor, self.critic)
                                  for module in model.modules() for name, buf in module._buffers.items()
                                  if buf is not None]
        distribution = getattr(self.actor, "distribution", None)
        self._captured_distribution = getattr(distribution, "_distribution", None)
        graph.replay()

    def _after_normalization_update(self) -> None:
        for module, name, captured in self._captured_buffers:
            current = module._buffers[name]
            if current is not captured:
                captured.copy_(current)
                module._buffers[name] = captured

    def _drop_graph(self) -> None:
        self._graph = None
        self._captured_buffers = []
        self._captured_distribution = None
        self._warmup_left = self.WARMUP_STEPS

    def _after_actor_release(self) -> None:
        self._drop_graph()  # the step was captured with the adaptive rule off: capture it again with it on

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        """SyncFreePPO's load; a graph captured before reads the old optimizer state, so capture again."""
        loaded = super().load(loaded_dict, load_cfg, strict)
        self._drop_graph()
        return loaded
