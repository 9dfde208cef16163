"""The racing task of a population: K members' environments as one `RacingEnv` of K·N environments.

Member k owns the environment slice k·N:(k+1)·N. The simulator, the two task kernels and the reward
arithmetic run once for all K·N environments; what differs between members lives in per-environment
parameter arrays filled from each member's `EnvConfig`:

- the reward scales, the term parameters (`reward.progress`, `sigma_d`, `entry_threshold`, read by the
  task kernels per environment; `clip_tight_pair_progress`, `speed_scale` on the torch side) and the
  death cost `scales.death`, one value per environment;
- the reward program (`reward.code`): a member with one has its own program, called on its own slice of
  the step (a `StepTransition` of N rows, as a lone run calls it), its terms its own; a program that fails
  (on the start states or later) fails its member alone, with the program's error (`member_errors`);
- the curriculum: the reset kernel reads its knobs (U, p0, mid-loop share, ϑ_max) per environment;
- domain randomisation: each member's slice is drawn by its own CPU generator from its own ranges;
- the Warp RNG state of each environment: member k's N states are the ones a lone `RacingEnv` of N
  environments seeded with member k's seed starts from.

So slice k steps exactly as a lone `RacingEnv(member_k, seed=seed_k)` would: the random streams depend on
(seed, index within the member), never on k or K. The keys the kernels take as one constant for all
environments (track, terminations, reset placement, the progress measure, ...) must be equal across the
members; `racelab.train.population.members.check_members` checks that before anything is built.

A term that some members switch off (weight 0) or do not have (another member's program's term) is a
column of zeros in their slices. Each member's reward
is summed over its own terms only (members with the same terms together): torch sums five or more
columns pairwise, so a sum that included another member's zero columns would round differently from the
lone run's. Episode statistics are summed per member and logged under each member's own term names.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
import torch

from racelab.config import EnvConfig
from racelab.tasks.racing_env import (
    RacingEnv,
    reward_progress,
    reward_speed,
    sample_env_params,
    weighted_terms,
)
from racelab.tasks.reward_check import RewardCodeError
from racelab.tasks.reward_program import (
    RewardProgram,
    call_time_limit_s,
    check_finite,
    evaluate_program,
    load_reward_program,
)
from racelab.tasks.transition import StepTransition


def _merged_order(lists: Sequence[Sequence[str]]) -> list[str]:
    """One order of all names that keeps each list's own order (each list is a subsequence of one order)."""
    out: list[str] = []
    for names in lists:
        at = 0
        for name in names:
            if name in out:
                at = out.index(name) + 1
            else:
                out.insert(at, name)
                at += 1
    return out


#: The one reward column of a member whose program failed on the start states (its rewards are NaN).
FAILED_PROGRAM_TERM = "failed_program"


class PopulationEnv(RacingEnv):
    """K members' racing tasks in one set of K·N environments (see the module docstring).

    Attributes:
        members: Each member's environment configuration (its `num_envs` is N).
        num_members: K.
        envs_per_member: N; member k owns environments k·N:(k+1)·N.
        member_term_names: Per member, the names of its reward terms (as a lone run names them).
        member_programs: Per member, its reward program (None: the built-in terms of its config).
        member_errors: The members whose program failed (on the start states or while training), with the
            error; their rows get NaN rewards, which the trainer fails them by.
    """

    def __init__(
        self,
        members: Sequence[EnvConfig],
        *,
        seeds: Sequence[int],
        device: str = "cpu",
        total_iterations: int = 1500,
        num_steps_per_env: int = 24,
        start_iteration: int = 0,
    ) -> None:
        """Build the K·N environments. `seeds`: each member's environment seed (a lone run's
        `train.seed + start_iteration`).
        """
        if not members:
            raise ValueError("a population needs at least one member")
        if len(seeds) != len(members):
            raise ValueError(f"{len(members)} members but {len(seeds)} seeds")
        self.members = [m.model_copy(deep=True) for m in members]
        self.num_members = len(self.members)
        self.envs_per_member = self.members[0].num_envs
        self._member_seeds = [int(s) for s in seeds]
        shared = self.members[0].model_copy(deep=True)
        shared.num_envs = self.num_members * self.envs_per_member
        super().__init__(shared, device=device, seed=self._member_seeds[0], total_iterations=total_iterations,
                         num_steps_per_env=num_steps_per_env, start_iteration=start_iteration)
        k = self.num_members
        self._death_cost = self._per_env([m.reward.scales.death for m in self.members])
        own = self.member_term_names
        stats = self._stat_names
        # Per member: the columns of the statistics a lone run of it logs, in its order.
        self._member_stats = [
            [stats.index(f"Episode_Reward/{t}") for t in [*own[j], "death"]]
            + [i for i, s in enumerate(stats) if not s.startswith("Episode_Reward/")]
            for j in range(k)
        ]
        self._log_sum = torch.zeros(k, len(stats), device=self.device)
        self._log_count = torch.zeros(k, device=self.device)
        # Members with the same terms, summed together: (environment rows, term columns) per term set.
        columns = list(self._term_names)
        by_terms: dict[tuple[str, ...], list[int]] = {}
        for j, names in enumerate(own):
            by_terms.setdefault(tuple(names), []).append(j)
        self._reward_groups = [
            (torch.cat([torch.arange(j * self.envs_per_member, (j + 1) * self.envs_per_member) for j in js]).to(
                self.device), torch.tensor([columns.index(t) for t in names], device=self.device))
            for names, js in by_terms.items()
        ]
        self._all_terms_shared = len(by_terms) == 1 and list(next(iter(by_terms))) == columns

    # ------------------------------------------------------------------ per member
    def member_slice(self, k: int) -> slice:
        """The environments of member k."""
        n = self.envs_per_member
        return slice(k * n, (k + 1) * n)

    def _per_env(self, values: Sequence[float | bool], dtype=torch.float32) -> torch.Tensor:
        """One value per member, repeated over its N environments. Shape: (K·N,)."""
        return torch.tensor(list(values), dtype=dtype, device=self.device).repeat_interleave(self.envs_per_member)

    def _randomize(self) -> None:
        """Each member's slice from its own generator, seeded as a lone run's `params_generator`."""
        self.params_generators = [torch.Generator().manual_seed(s) for s in self._member_seeds]
        for k, (member, generator) in enumerate(zip(self.members, self.params_generators, strict=True)):
            if member.randomization.enabled:
                sample_env_params(self.sim, member.randomization, generator, envs=self.member_slice(k))

    def _term_params(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each member's progress measure (global or projection, σ_d) and entry threshold in its rows."""
        rewards = [m.reward for m in self.members]
        return (self._per_env([int(r.progress == "projection") for r in rewards], dtype=torch.int32),
                self._per_env([r.sigma_d for r in rewards]), self._per_env([r.entry_threshold for r in rewards]))

    def _initial_rng_states(self, seed: int) -> np.ndarray:
        n = self.envs_per_member
        return np.concatenate([np.random.default_rng(s).integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
                               for s in self._member_seeds])

    def _make_terms(self) -> dict[str, tuple[torch.Tensor, Callable[[StepTransition], torch.Tensor]]]:
        """Every built-in term some member without a program uses, each weighted per environment (0 in the
        slices of the members that switch it off or run a program), with the term parameters per environment.
        """
        own = [{} if m.reward.code else weighted_terms(m.reward) for m in self.members]
        names = _merged_order([list(t) or ["none"] for t, m in zip(own, self.members, strict=True)
                               if not m.reward.code])
        rewards = [m.reward for m in self.members]
        clip = self._per_env([r.clip_tight_pair_progress for r in rewards], dtype=torch.bool)
        scale = self._per_env([r.speed_scale for r in rewards])
        params: dict[str, Callable[[StepTransition], torch.Tensor]] = {
            "progress": lambda t: reward_progress(t, clip_tight_pair=clip),
            "speed": lambda t: reward_speed(t, scale=scale),
            "none": lambda t: torch.zeros_like(t.speed),
        }
        terms = {}
        for name in names:
            weight = self._per_env([t[name][0] if name in t else 0.0 for t in own])
            fn = params.get(name) or next(t[name][1] for t in own if name in t)
            terms[name] = (weight, fn)
        return terms

    # ------------------------------------------------------------------ reward programs
    def _load_reward_programs(self) -> None:
        """Each member's program (one load per distinct source); the base class's single program is unused."""
        loaded: dict[str, RewardProgram] = {}
        self.member_programs: list[RewardProgram | None] = []
        self.member_errors: dict[int, str] = {}  # members whose program failed: the reason
        for k, m in enumerate(self.members):
            code = m.reward.code
            if code and code not in loaded:
                try:
                    loaded[code] = load_reward_program(code)
                except RewardCodeError as exc:
                    raise RewardCodeError(f"the reward program of member {k}: {exc}") from None
            self.member_programs.append(loaded[code] if code else None)
        self.reward_program = None

    @property
    def reads_state(self) -> bool:
        """Whether some member runs a reward program (the transition then carries the state fields)."""
        return any(p is not None for p in self.member_programs)

    def member_transition(self, t: StepTransition, k: int) -> StepTransition:
        """Member k's rows of a step: what a lone run of it hands its reward program."""
        rows = self.member_slice(k)
        return StepTransition(**{f.name: v[rows] if isinstance(v := getattr(t, f.name), torch.Tensor) else v
                                 for f in dataclasses.fields(StepTransition)})

    def _start_term_names(self) -> list[str]:
        """Every member's term names (`member_term_names`: a program's after its numeric check on the
        member's start states, else its built-in terms), merged into the columns of the episode sums. A
        program that fails that check fails its member alone (`member_errors`; one column,
        `FAILED_PROGRAM_TERM`, of NaN rewards), where a lone run of it fails on construction.
        """
        t = self._transition() if self.reads_state else None
        own = []
        for k, (member, program) in enumerate(zip(self.members, self.member_programs, strict=True)):
            if program is None:
                own.append(list(weighted_terms(member.reward)) or ["none"])
                continue
            try:
                own.append(list(check_finite(program, self.member_transition(t, k))))
            except RewardCodeError as exc:
                self.member_errors[k] = f"reward program, on the start states: {exc}"
                own.append([FAILED_PROGRAM_TERM])
                continue
            if program.time_limit_s is None:  # one limit per program: its members' slices are of one size
                program.time_limit_s = call_time_limit_s(self.member_transition(t, k))
        self.member_term_names = own
        return _merged_order(own)

    def _reward_terms(self, t: StepTransition) -> dict[str, torch.Tensor]:
        """The built-in terms over all environments, then each program member's terms in its own rows.

        A program that raises (or changes its term names) fails its member alone, as it would fail a lone
        run: its rows get NaN rewards, which the trainer fails the member by, with the program's error from
        `member_errors`; the program is not called again.
        """
        out = {name: weight * fn(t) for name, (weight, fn) in self.terms.items()}
        for k, program in enumerate(self.member_programs):
            if program is None:
                continue
            rows = self.member_slice(k)
            terms: dict[str, torch.Tensor] | None = None
            if k not in self.member_errors:
                try:
                    terms = evaluate_program(program, self.member_transition(t, k))
                    if set(terms) != set(self.member_term_names[k]):
                        raise RewardCodeError(f"the reward program changed its term names to {sorted(terms)}")
                except RewardCodeError as exc:
                    self.member_errors[k] = f"reward program: {exc}"
                    terms = None
            if terms is None:
                terms = {name: torch.full((self.envs_per_member,), torch.nan, device=self.device)
                         for name in self.member_term_names[k]}
            for name, value in terms.items():
                column = out.get(name)
                if column is None:
                    column = out[name] = torch.zeros(self.num_envs, device=self.device)
                column[rows] = value
        return out

    def _total_reward(self, values: torch.Tensor) -> torch.Tensor:
        """Each member's sum over its own terms (see the module docstring). Shape: (K·N, terms) → (K·N,)."""
        if self._all_terms_shared:
            return values.sum(dim=1)
        total = torch.empty(values.shape[0], device=values.device, dtype=values.dtype)
        for rows, cols in self._reward_groups:
            total[rows] = values[rows][:, cols].sum(dim=1)
        return total

    def _set_knobs(self) -> None:
        """Each member's curriculum knobs into its rows, when any of them changes."""
        values = tuple(self._curriculum_knobs(m) for m in self.members)
        if values != self._knob_values:
            for k, knobs in enumerate(values):
                rows = self.member_slice(k)
                for j, v in enumerate(knobs):
                    self._knobs[rows, j].fill_(v)
            self._knob_values = values

    # ------------------------------------------------------------------ episode log
    def _add_episode_stats(self, ended: torch.Tensor, done: torch.Tensor) -> None:
        k, n = self.num_members, self.envs_per_member
        self._log_sum += ended.view(k, n, -1).sum(dim=1)
        self._log_count += done.view(k, n).sum(dim=1)

    def _episode_log(self) -> list[dict[str, torch.Tensor | float]]:  # type: ignore[override]
        """Per member, the log a lone run of it gives at the end of an iteration (its own term names)."""
        counts = self._log_count.tolist()  # the one host sync of an iteration
        means = self._log_sum / self._log_count.clamp(min=1.0)[:, None]
        self._log_sum.zero_()
        self._log_count.zero_()
        rho = min(1.0, (self.iteration - 1) / max(1, self.total_iterations))
        logs = []
        for k, member in enumerate(self.members):
            log: dict[str, torch.Tensor | float] = {}
            if counts[k] > 0:
                own = [*self.member_term_names[k], "death"]
                names = [f"Episode_Reward/{t}" for t in own] + [s for s in self._stat_names
                                                                 if not s.startswith("Episode_Reward/")]
                log = {name: means[k, col] for name, col in zip(names, self._member_stats[k], strict=True)}
            stage, _, _ = self.curriculum_stage(rho, cfg=member)
            log["Curriculum/rho"] = rho
            log["Curriculum/stage"] = float(stage)
            log["Curriculum/midloop_share"] = self.midloop_share(rho, cfg=member)
            logs.append(log)
        return logs
