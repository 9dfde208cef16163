"""`platform search --study reward_code`: an Eureka-style search over reward code (Ma et al., 2023).

Rounds of K candidate reward programs. Round 1 holds the study's initial program (the seed's reward, as a
baseline the search can only improve on) and K − 1 candidates made from it; each later round holds K
candidates made from the best programs so far: mutations of the best (add, drop or replace a term,
change a form or a parameter, rescale a weight) and recombinations of the best two
(racelab.search.reward_code), drawn with an RNG seeded by (study seed, round, sample). With `--proposer
CMD` the candidates come from a user command instead: it reads the reward reflection as JSON on stdin
and writes a reward module on stdout (an LLM client, for instance).

Each candidate is one run of the run store (study `reward_code`, trial = the candidate's global index,
`origin` = its round, sample, parents, how it was made and its spec), performed by the Worker like any
run; the module is the run's `env.reward.code` and `reward.py` in its directory. A candidate whose code
fails the static or the numeric check (racelab.search.reward_code.check_program: the numeric check runs
in a process of its own with time and memory limits, so a module that hangs or exhausts memory is refused,
not fatal), or a proposer that fails, is recorded as a failed run with the reason and the search goes on.
When a run finishes, its reward reflection (racelab.search.reflection) and objective
(racelab.train.objective.objective_value) are added to its results. The best program over all rounds so far
is carried forward.

With `population=K` (`platform search --study reward_code --population K`) a round's candidates that pass
the checks train K at a time as one population in this process (racelab.train.population: one environment
of K·N envs, member k with its own reward program), each still its own run of the store (a population is a
group), evaluated and reflected on as above; a cuda preset named `full` trains each round (up to 16 candidates)
as one population by default.

Resumable: the candidates are found again in the run store by (round, sample); rerunning the command
continues with the missing ones and never trains a finished candidate twice. The candidates' runs are owned
by the study (`owner` "study:NAME": the embedded worker performs only them); interrupted (Ctrl-C), the
search cancels those that had not finished, and the next run of the command queues them again. A round's
population interrupted by Ctrl-C or `kill -9` goes on from every member's last checkpoint.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from racelab.config import ConfigError, RaceConfig, dump_config, resolve
from racelab.runs import FINAL, Run, RunStore
from racelab.runs.population import (
    perform_population_here,
    population_folder,
    queue_population,
    resume_population,
)
from racelab.runs.progress import RunProgress, batch_eta_s, format_duration
from racelab.runs.store import INTERRUPTED
from racelab.search.driver import RunDriver
from racelab.search.reflection import format_reflection, reflect_run
from racelab.search.reward_code import ProgramSpec, check_program, code_rng, make_candidate, render_program
from racelab.search.study import (
    Evaluation,
    PresetBase,
    apply_preset,
    base_config,
    check_device,
    default_population,
    find_study,
    study_kind,
    validate_study_file,
)
from racelab.tasks.reward_check import ENTRY, STATE_FIELDS, RewardCodeError
from racelab.tasks.tracks import check_track
from racelab.train.objective import objective_value


class CodePreset(PresetBase):
    """A budget of a reward-code study."""

    rounds: int | None = Field(None, ge=1)
    samples: int | None = Field(None, ge=1)


class CodeStudySpec(BaseModel):
    """A reward-code study file (`kind: reward_code`)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["reward_code"]
    name: str = Field(min_length=1)
    description: str = ""
    base: str = Field("experiments/racing.yaml", description="Base experiment YAML (relative to the repo).")
    initial: ProgramSpec = Field(description="The program of round 1's first candidate (the seed's reward).")
    rounds: int = Field(5, ge=1, description="Rounds (Eureka: 5).")
    samples: int = Field(16, ge=1, description="Candidates per round (Eureka: 16).")
    seed: int = Field(0, description="Seed of the candidates' RNG (mutation, recombination).")
    recombine_p: float = Field(0.25, ge=0, le=1, description="Chance a candidate recombines the two best.")
    train_seed: int = Field(0, description="Training seed of every candidate (the same: the reward differs).")
    proposer_timeout_s: float = Field(300.0, gt=0, description="Seconds a --proposer command may take.")
    evaluation: Evaluation = Field(default_factory=Evaluation)
    presets: dict[str, CodePreset] = Field(default_factory=dict)


def load_code_study(name_or_path: str) -> tuple[CodeStudySpec, Path]:
    """A reward-code study by name or path; errors name the file and the key."""
    path = find_study(name_or_path)
    if study_kind(path) != "reward_code":
        raise ConfigError(f"{path}: not a reward_code study (kind: reward_code)")
    return validate_study_file(path, CodeStudySpec), path  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------- candidates
@dataclass(frozen=True)
class Candidate:
    """A candidate as the run store holds it."""

    run: Run

    @property
    def round(self) -> int:
        """Round, from 1."""
        return int(self.run.origin["round"])

    @property
    def sample(self) -> int:
        """Sample within the round, from 0."""
        return int(self.run.origin["sample"])

    @property
    def code(self) -> str | None:
        """The reward module (also for a candidate rejected before it ran)."""
        return self.run.config.get("env", {}).get("reward", {}).get("code") or self.run.origin.get("code")

    @property
    def spec(self) -> ProgramSpec | None:
        """The template spec, when the program came from templates."""
        raw = self.run.origin.get("spec")
        return ProgramSpec.model_validate(raw) if raw else None

    @property
    def objective(self) -> float | None:
        """The study objective (lower is better); None unless the run succeeded."""
        if self.run.status != "succeeded" or not self.run.results:
            return None
        return objective_value([self.run.results])


def load_candidates(store: RunStore, study: str) -> dict[tuple[int, int], Candidate]:
    """The study's candidates by (round, sample)."""
    runs, _ = store.list(study=study, limit=1_000_000)
    out = {}
    for r in sorted(runs, key=lambda r: r.id):
        if r.origin and "round" in r.origin and "sample" in r.origin:
            out.setdefault((int(r.origin["round"]), int(r.origin["sample"])), Candidate(r))
    return out


def ranked(candidates: list[Candidate]) -> list[Candidate]:
    """Candidates that finished with an objective, best first (ties: the earlier one)."""
    done = [c for c in candidates if c.objective is not None]
    return sorted(done, key=lambda c: (c.objective, c.run.id))


class ProposerError(RuntimeError):
    """The proposer command failed; the message says how."""


def call_proposer(command: str, payload: dict[str, Any], *, timeout_s: float) -> str:
    """Run the user's proposer: `payload` as JSON on stdin, a reward module on stdout (a Markdown code fence
    around it is removed, as LLM clients tend to add one). The command line is split as a shell would, but no
    shell runs it (use `sh -c '…'` for pipes).
    """
    try:
        proc = subprocess.run(shlex.split(command), input=json.dumps(payload), capture_output=True, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise ProposerError(f"proposer timed out after {timeout_s:g} s: {command}") from None
    except OSError as exc:
        raise ProposerError(f"proposer could not start: {exc}") from None
    if proc.returncode != 0:
        tail = proc.stderr.strip()[-1500:]
        raise ProposerError(f"proposer exited with code {proc.returncode}" + (f"; its stderr:\n{tail}" if tail else ""))
    code = proc.stdout.strip()
    if code.startswith("```"):
        lines = code.splitlines()
        code = "\n".join(lines[1:-1] if lines[-1].strip() == "```" else lines[1:]).strip()
    if not code:
        raise ProposerError("proposer returned no code (empty stdout)")
    return code + "\n"


def _summary(c: Candidate) -> dict[str, Any]:
    res = c.run.results or {}
    return {"run_id": c.run.id, "round": c.round, "sample": c.sample, "status": c.run.status,
            "how": c.run.origin.get("how"), "objective": c.objective, "three_lap_time_s": res.get("three_lap_time_s"),
            "success_rate": res.get("success_rate"), "gates_passed_mean": res.get("gates_passed_mean"),
            "error": (c.run.error or "").strip()[-500:] or None}


def proposer_payload(study: str, round_: int, sample: int, best: Candidate | None, initial_code: str,
                     previous: list[Candidate]) -> dict[str, Any]:
    """What the proposer reads: the task, the best program with its results and reflection, the previous
    round's candidates.
    """
    reflection = (best.run.results or {}).get("reflection") if best else None
    return {
        "study": study,
        "round": round_,
        "sample": sample,
        "contract": (f"Write a Python module defining one function `{ENTRY}(s)` returning a dict of short names to "
                     "per-environment float tensors (already weighted; their sum is the step reward). No imports; "
                     "`torch` and `math` are in scope. Read only these fields of s, and only read them: no `x += …`, "
                     "`out=`, in-place methods (`add_`, …) or item/attribute assignment; exponents are numeric "
                     "literals of at most 16; the cost of a call may grow at most linearly with the number of "
                     "environments."),
        "state_fields": sorted(STATE_FIELDS),
        "best": {
            **(_summary(best) if best else {"run_id": None, "objective": None}),
            "code": best.code if best else initial_code,
            "reflection": reflection,
            "reflection_text": format_reflection(reflection) if reflection else None,
        },
        "previous_round": [_summary(c) for c in previous],
    }


@dataclass(frozen=True)
class _Pending:
    """A candidate made and checked, not yet in the run store."""

    cfg: RaceConfig
    origin: dict[str, Any]
    spec: ProgramSpec | None
    error: str | None


# ---------------------------------------------------------------------------------------------- the search
def _fmt(v: float | None, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def format_candidate(c: Candidate) -> str:
    """One line: round, sample, run, state, objective, gates, three laps, success, how it was made."""
    res = c.run.results or {}
    succ = res.get("success_rate")
    succ = _fmt(None if succ is None else 100 * succ, ".0f")
    line = (f"round {c.round:2d} cand {c.sample:2d} | run {c.run.id:4d} | {c.run.status:9s} | objective "
            f"{_fmt(c.objective, '.2f'):>8} | gates {_fmt(res.get('gates_passed_mean'), '.2f'):>5} | 3 laps "
            f"{_fmt(res.get('three_lap_time_s'), '.2f'):>6} s | success {succ:>3} % | {c.run.origin.get('how', '')}")
    if c.run.status == "failed" and c.run.error:
        line += f" | {c.run.error.strip().splitlines()[-1][:160]}"
    return line


class CodeSearch:
    """One reward-code search on a run store (see the module docstring); `run()` performs or resumes it."""

    def __init__(self, spec: CodeStudySpec, *, store: RunStore, preset: str | None = None, rounds: int | None = None,
                 samples: int | None = None, proposer: str | None = None, proposer_timeout_s: float | None = None,
                 device: str | None = None, slots: int = 1,
                 workspace: Path | None = None, embedded_worker: bool = True, output: Path | None = None,
                 poll_s: float = 2.0, executor: dict[str, Any] | None = None, population: int | None = None) -> None:
        self.spec, self.overrides = apply_preset(spec, preset)
        self.preset = preset
        if rounds is not None:
            self.spec.rounds = rounds
        if samples is not None:
            self.spec.samples = samples
        if proposer_timeout_s is not None:
            self.spec.proposer_timeout_s = proposer_timeout_s
        if device is not None:
            self.overrides["train.device"] = device
        self.store = store
        self.proposer = proposer
        self.base: RaceConfig = resolve(self.overrides, base_config(self.spec))
        check_track(self.base)
        if embedded_worker:
            check_device(self.base.train.device, "train.device")
        self.output = output or Path("experiments") / "generated" / f"{self.spec.name}_best.yaml"
        self.slots = slots
        # Candidates per population (0: one run at a time); by default a whole round for a cuda `full` preset.
        if population is None:  # the default only where the runs would otherwise train here, one at a time
            population = (default_population(preset, self.base, self.spec.samples)
                          if embedded_worker and not executor and slots == 1 else 0)
        if population < 0:
            raise ConfigError(f"--population must be 0 (one run at a time) or more (got {population})")
        self.population = population
        if self.population and (not embedded_worker or executor or slots != 1):
            raise ConfigError("a population trains here, in one process (no --no-worker, --executor or --slots)")
        self.workspace = workspace or Path("runs") / "populations"
        self.owner = f"study:{self.spec.name}"[:200]
        # `executor`: the embedded executor's options (racelab.runs.executors.make_executor), e.g. {"executor": "ray"}.
        # The embedded worker performs the candidates that train alone (those of a round made one run at a
        # time, also when the search goes on with populations); populations train in this process.
        self.driver = RunDriver(store, owner=self.owner, name=f"search:{self.spec.name}",
                                title=f"study {self.spec.name}", slots=slots, workspace=workspace,
                                embedded_worker=embedded_worker, executor=executor, poll_s=poll_s)
        self.reported: set[int] = set()

    # -------------------------------------------------------------------------- making candidates
    def _create(self, *, round_: int, sample: int, code: str | None, spec: ProgramSpec | None, how: str,
                source: str, parents: list[Candidate], error: str | None = None) -> _Pending:
        """A candidate checked and ready to record (`_record`; a population records a round's together)."""
        if error is None:
            try:  # in a separate process with time and memory limits, at the training env count
                check_program(code, train_envs=self.base.env.num_envs)
            except RewardCodeError as exc:
                error = f"reward code rejected: {exc}"
        cfg = self.base.model_copy(deep=True)
        cfg.name = f"{self.spec.name}-r{round_}-c{sample}"
        if error is None:
            cfg.env.reward.code = code
        origin = {"round": round_, "sample": sample, "source": source, "how": how,
                  "parents": [p.run.id for p in parents], "spec": spec.model_dump() if spec else None}
        if source == "proposer":
            origin["proposer"] = self.proposer
        if error is not None and code:
            origin["code"] = code[:20_000]
        return _Pending(cfg, origin, spec, error)

    def _record(self, c: _Pending) -> Candidate:
        """One candidate as a run of its own (queued, or failed with the reason)."""
        trial = self.store.list(study=self.spec.name, limit=1)[1]
        run = self.store.create_run(name=c.cfg.name, config=c.cfg.model_dump(mode="json"), seed=self.spec.train_seed,
                                    experiment=self.spec.base, study=self.spec.name, trial=trial,
                                    device=c.cfg.train.device, evaluation=self.spec.evaluation.model_dump(),
                                    origin=c.origin, failed=c.error, owner=self.owner)
        return Candidate(run)

    def _record_population(self, round_: int, pending: list[_Pending]) -> list[Candidate]:
        """Candidates that passed the checks as one population (one group; its training folder written)."""
        trial = self.store.list(study=self.spec.name, limit=1)[1]
        _, runs = queue_population(
            self.store, self.workspace, f"{self.spec.name}-r{round_}",
            [{"name": c.cfg.name, "config": c.cfg.model_dump(mode="json"), "seed": self.spec.train_seed,
              "trial": trial + j, "origin": c.origin} for j, c in enumerate(pending)],
            experiment=self.spec.base, study=self.spec.name, device=self.base.train.device,
            evaluation=self.spec.evaluation.model_dump(), owner=self.owner)
        return [Candidate(r) for r in runs]

    def _from_templates(self, round_: int, sample: int, parents: list[tuple[ProgramSpec, Candidate | None]],
                        tried: set[str]) -> _Pending:
        spec, how = make_candidate([p for p, _ in parents], code_rng(self.spec.seed, round_, sample), tried=tried,
                                   recombine_p=self.spec.recombine_p)
        used = [c for _, c in (parents[:2] if how.startswith("recombine") else parents[:1]) if c is not None]
        if used:
            how += f" of run {', '.join(str(c.run.id) for c in used)}"
        return self._create(round_=round_, sample=sample, code=render_program(spec, origin=how), spec=spec, how=how,
                            source="template", parents=used)

    def _from_proposer(self, round_: int, sample: int, best: Candidate | None, previous: list[Candidate]) -> _Pending:
        payload = proposer_payload(self.spec.name, round_, sample, best, render_program(self.spec.initial), previous)
        parents = [best] if best else []
        how = f"proposer, from run {best.run.id}" if best else "proposer"
        try:
            code = call_proposer(self.proposer, payload, timeout_s=self.spec.proposer_timeout_s)
        except ProposerError as exc:
            return self._create(round_=round_, sample=sample, code=None, spec=None, how=how, source="proposer",
                                parents=parents, error=str(exc))
        return self._create(round_=round_, sample=sample, code=code, spec=None, how=how, source="proposer",
                            parents=parents)

    def queue_round(self, round_: int, have: dict[tuple[int, int], Candidate]) -> None:
        """Create the round's missing candidates, in sample order (so a resumed round draws the same)."""
        earlier = [c for (r, _), c in sorted(have.items()) if r < round_]
        best_first = ranked(earlier)
        templated = [c for c in best_first if c.spec is not None]  # mutation needs a spec (not proposer code)
        previous = [c for (r, _), c in sorted(have.items()) if r == round_ - 1]
        together: list[tuple[int, _Pending]] = []  # candidates to train as populations, by sample
        for k in range(self.spec.samples):
            if (round_, k) in have:
                continue
            if round_ == 1 and k == 0:
                spec = self.spec.initial
                c = self._create(round_=1, sample=0, code=render_program(spec, origin="the study's initial program"),
                                 spec=spec, how="initial", source="initial", parents=[])
            elif self.proposer:  # from the best so far; in round 1 the initial program (not trained yet)
                c = self._from_proposer(round_, k, best_first[0] if best_first else have.get((1, 0)), previous)
            else:
                tried = {c.spec.key() for (r, j), c in sorted(have.items()) if c.spec and (r, j) < (round_, k)}
                tried |= {p.spec.key() for _, p in together if p.spec}
                c = self._from_templates(round_, k, self._template_parents(templated, have), tried)
            if self.population and c.error is None:
                together.append((k, c))
                continue
            have[(round_, k)] = self._record(c)
            if have[(round_, k)].run.status == "failed":
                self._report(have[(round_, k)])
        for at in range(0, len(together), self.population or 1):
            chunk = together[at:at + self.population]
            for (k, _), c in zip(chunk, self._record_population(round_, [p for _, p in chunk]), strict=True):
                have[(round_, k)] = c

    def _template_parents(self, templated: list[Candidate],
                          have: dict[tuple[int, int], Candidate]) -> list[tuple[ProgramSpec, Candidate | None]]:
        """The best template programs so far, best first; before any finished (round 1, or nothing succeeded
        yet): the initial program, with its candidate when it has one.
        """
        if templated:
            return [(c.spec, c) for c in templated]
        initial = have.get((1, 0))
        return [(self.spec.initial, initial if initial is not None and initial.spec is not None else None)]

    # -------------------------------------------------------------------------- waiting and recording
    def _report(self, c: Candidate) -> None:
        if c.run.id not in self.reported:
            self.reported.add(c.run.id)
            print(format_candidate(c), flush=True)

    def _settle(self, c: Candidate) -> Candidate:
        """Refresh a candidate; a succeeded one gets its reflection and objective once."""
        run = self.store.get(c.run.id)
        c = Candidate(run)
        if run.status == "succeeded" and run.results is not None and "reflection" not in run.results:
            reflection = reflect_run(run.run_dir) if run.run_dir else None
            c = Candidate(self.store.add_results(run.id, {"reflection": reflection, "objective": c.objective}))
        return c

    def _train_populations(self, keys: list[tuple[int, int]], have: dict[tuple[int, int], Candidate]) -> None:
        """Train the round's populations that have members left to train, here; each goes on from its
        members' last checkpoints (after Ctrl-C or a kill -9 of an earlier search).
        """
        groups = sorted({have[k].run.group_id for k in keys if have[k].run.group_id is not None})
        for group in groups:
            runs = self.store.group_of(group)
            if all(r.status in FINAL and not (r.error or "").startswith(INTERRUPTED) for r in runs):
                continue
            folder = population_folder(self.store, runs)
            resume_population(self.store, folder)
            print(f"population {folder.name}: {len(runs)} candidates (runs {runs[0].id}–{runs[-1].id})", flush=True)
            perform_population_here(self.store, folder, log=lambda line: print(line, flush=True))

    def _wait(self, round_: int, have: dict[tuple[int, int], Candidate]) -> None:
        keys = [k for k in sorted(have) if k[0] == round_]
        self._train_populations(keys, have)  # whatever the mode now: a population goes on as one

        def settle() -> bool:
            for k in keys:
                have[k] = self._settle(have[k])
                if have[k].run.status in FINAL:
                    self._report(have[k])
            return all(have[k].run.status in FINAL for k in keys)

        def show(progress: RunProgress) -> None:
            runs = [have[k].run for k in keys]
            done = sum(r.status in FINAL for r in runs)
            eta = batch_eta_s(runs, self.slots)
            progress.update(runs, {c.run.id: f"round {r} cand {j}" for (r, j), c in have.items()},
                            header=f"round {round_}: {done} of {len(keys)} candidates finished"
                            + (f", the rest in {format_duration(eta)}" if eta is not None else ""))

        self.driver.wait(settle, show=show)

    # -------------------------------------------------------------------------- the loop
    def run(self) -> dict[str, Any]:
        """Perform (or resume) all rounds; returns the best candidate (None if none finished)."""
        s = self.spec
        source = f"proposer {self.proposer!r}" if self.proposer else "templates"
        shown = self.preset or f"none (--preset: {', '.join(s.presets) or 'none'})"
        print(f"study {s.name!r}: {s.rounds} rounds × {s.samples} candidates from {source}, preset {shown}, "
              f"database {self.store.url}", flush=True)
        self.driver.requeue_orphans(self.store.list(study=s.name, status="running", limit=1_000_000)[0])
        have = load_candidates(self.store, s.name)
        again = self.store.requeue_interrupted([c.run.id for c in have.values()], self.owner)
        if again:
            print(f"run {', '.join(map(str, again))} queued again (interrupted before)", flush=True)
            have = load_candidates(self.store, s.name)
        with self.driver.running(what=f"run(s) of study {s.name!r}", stopped="the search was stopped",
                                 again="resume"):
            for r in range(1, s.rounds + 1):
                self.queue_round(r, have)
                self._wait(r, have)
                best = ranked(list(have.values()))
                if best:
                    print(f"after round {r}: best run {best[0].run.id} (objective {best[0].objective:.2f}): "
                          f"{best[0].run.origin.get('how')}", flush=True)
        return self._finish([c for (r, k), c in sorted(have.items()) if r <= s.rounds and k < s.samples])

    def _finish(self, candidates: list[Candidate]) -> dict[str, Any]:
        print("\n" + "\n".join(format_candidate(c) for c in candidates), flush=True)
        best = ranked(candidates)
        if not best:
            print("no candidate finished", flush=True)
            return {"study": self.spec.name, "best": None}
        b = best[0]
        out = write_best_program(self.spec, b, self.output)
        print(f"\nbest: run {b.run.id} (round {b.round}, candidate {b.sample}), objective {b.objective:.2f}\n"
              f"{b.code}\nbest configuration written to {out} (module: {out.with_suffix('.py')})", flush=True)
        return {"study": self.spec.name, "best": {"run_id": b.run.id, "round": b.round, "sample": b.sample,
                                                  "objective": b.objective, "code": b.code, "config": str(out)}}


def write_best_program(spec: CodeStudySpec, best: Candidate, out: Path) -> Path:
    """The base experiment (its own budget, not the preset's) with the best program as `env.reward.code`,
    and the module beside it as `<out>.py`.
    """
    cfg = resolve({"env.reward.code": best.code}, base_config(spec))
    cfg.name = f"{spec.name}-best"
    out.parent.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out)
    header = (f"# Best reward program of study {spec.name!r}, written {time.strftime('%Y-%m-%d %H:%M:%S')}: run "
              f"{best.run.id} (round {best.round}, candidate {best.sample}), objective {best.objective:.2f}.\n"
              f"# Made by: {best.run.origin.get('how')}\n")
    out.write_text(header + out.read_text())
    out.with_suffix(".py").write_text(best.code)
    return out


def run_code_search(spec: CodeStudySpec, **kwargs) -> dict[str, Any]:
    """Run (or resume) a reward-code search; keyword arguments as `CodeSearch`."""
    return CodeSearch(spec, **kwargs).run()
