"""Reward programs from templates: the term library, program specs, rendering and mutation.

A `ProgramSpec` lists terms; each `TermSpec` names a form of the library (`TERM_LIBRARY`), its weight
and its parameters. `render_program` writes the spec as a Python reward module (jinja2 templates in
`racelab/search/templates/`, one per form) with one function `reward_terms(s)` over the environment's
tensors (racelab.tasks.racing_env.StepTransition), returning the weighted terms by name. The term's name in
the program is its form's name, and a program holds at most one form of each family (the forms of one
family are alternatives for the same idea, e.g. clamped or tanh-saturated progress).

`mutate` and `recombine` make the candidates of a search round from the current best programs, with a
seeded `random.Random` so that a search (and its resumption) draws the same candidates:
    add       a term of a family the program lacks (default parameters, its default weight × U(½, 2))
    drop      a term (a program keeps at least one)
    replace   a term by one of a family the program lacks
    form      a term's form by another of its family (the weight carried over, clipped to the new range)
    param     one parameter: a float × exp(N(0, 0.35)) clipped to its range, a switch flipped
    rescale   a weight × exp(U(−ln 2.5, ln 2.5)), clipped to the form's range (the sign never changes)
    recombine per family, the term of one parent or the other (uniform crossover)

`check_program` is the gate every program passes before training: the static check
(racelab.tasks.reward_check), then the numeric check in a separate process (racelab.search.reward_sandbox):
every term finite on batches of synthetic states (`probe_states`) that include the degenerate and edge ones
a division or a normalisation trips over (hovering, sitting on the gate centre, the next gate on top of
the target, saturated actions, crash and pass steps, the first step after a reset), at 256 and at the
training env count, and a time per call within a multiple of the seed reward's.
"""

from __future__ import annotations

import json
import math
import random
from dataclasses import dataclass, field
from pathlib import Path

import jinja2
from pydantic import BaseModel, ConfigDict, Field, model_validator

from racelab.search.reward_sandbox import DEFAULT_TRAIN_ENVS, default_sandbox, probe_states
from racelab.tasks.reward_check import RewardCodeError

TEMPLATES = Path(__file__).parent / "templates"


@dataclass(frozen=True)
class FloatParam:
    """A float parameter of a form: default and the range mutation keeps it in."""

    default: float
    low: float
    high: float


@dataclass(frozen=True)
class TermForm:
    """One functional form of the library (template `templates/terms/<name>.py.j2`).

    Attributes:
        name: The form, and the term's name in a program.
        family: Forms of one family are alternatives for one another; a program holds one per family.
        doc: What it rewards, one line (written above its block in the generated module).
        weight: Default weight; its sign says reward (> 0) or penalty (< 0).
        weight_range: (low, high), of the weight's sign; mutation keeps the weight inside.
        floats: Float parameters by name.
        switches: Boolean parameters by name → default.
    """

    name: str
    family: str
    doc: str
    weight: float
    weight_range: tuple[float, float]
    floats: dict[str, FloatParam] = field(default_factory=dict)
    switches: dict[str, bool] = field(default_factory=dict)

    def defaults(self) -> dict[str, float | bool]:
        """Default parameters."""
        return {**{k: p.default for k, p in self.floats.items()}, **self.switches}


_SPEED = FloatParam(3.0, 0.5, 10.0)  # m/s: tanh(|v|/v0) saturates around the powerloop's 4–8 m/s
_LIBRARY = [
    TermForm("progress", "progress", "dense progress clamp(ΔG, −c, c), 0 on a pass step (seed eq. 3)",
             15.0, (1.0, 80.0), {"clip": FloatParam(1.0, 0.1, 2.0)}, {"clip_tight_pair": True}),
    TermForm("progress_tanh", "progress", "dense progress c·tanh(ΔG / c), 0 on a pass step",
             15.0, (1.0, 80.0), {"scale": FloatParam(1.0, 0.02, 2.0)}, {"clip_tight_pair": True}),
    TermForm("gate", "gate", "gate-pass bonus, 1 when the crossing test fires (seed eq. 4)", 55.0, (5.0, 200.0)),
    TermForm("gate_fast", "gate", "gate-pass bonus growing with the speed of the pass, 1 + k·tanh(|v| / v0)",
             40.0, (5.0, 200.0), {"gain": FloatParam(0.5, 0.05, 3.0), "speed_scale": FloatParam(5.0, 1.0, 12.0)}),
    TermForm("time", "time", "1 per step (weighted < 0: the price of time)", -0.08, (-0.5, -0.005)),
    TermForm("speed", "speed", "speed bonus tanh(|v| / v0) in any direction (seed section II, ablated)",
             1.0, (0.05, 5.0), {"speed_scale": _SPEED}),
    TermForm("speed_to_gate", "speed", "productive speed: tanh(max(v · d̂_gate, 0) / v0) toward the target gate",
             1.0, (0.05, 5.0), {"speed_scale": _SPEED}),
    TermForm("smooth", "smooth", "action change ‖a(t) − a(t−1)‖² (seed section II, ablated; weighted < 0)",
             -0.05, (-1.0, -0.001)),
    TermForm("body_rate", "body_rate", "body rates (‖ω‖ / ω0)² of dynamically wasteful flight (weighted < 0)",
             -0.02, (-0.5, -0.0005), {"rate_scale": FloatParam(5.0, 1.0, 15.0)}),
    TermForm("crash", "crash", "1 on a contact after the warm-up (seed section II, ablated; weighted < 0)",
             -1.0, (-5.0, -0.05)),
    TermForm("entry", "entry", "one-time entry half-plane bonus before a tight pair (seed section II, ablated)",
             20.0, (1.0, 50.0)),
    TermForm("gate_alignment", "alignment",
             "velocity along the direction through the target gate, cos∠(v, −n)·tanh(|v| / v0) (seed section V)",
             0.5, (0.02, 5.0), {"speed_scale": FloatParam(2.0, 0.5, 8.0)}),
    TermForm("approach_alignment", "alignment",
             "velocity along a blend of the line to the gate centre and the through-gate direction",
             0.5, (0.02, 5.0), {"blend": FloatParam(1.0, 0.0, 4.0), "speed_scale": FloatParam(2.0, 0.5, 8.0)}),
    TermForm("thrust_next_gate", "coupling",
             "near the gate, thrust along a body z-axis tilted toward the next gate (attitude, thrust, next gate)",
             0.5, (0.02, 5.0), {"gain": FloatParam(1.0, 0.1, 3.0), "sigma": FloatParam(1.0, 0.2, 4.0)}),
    TermForm("thrust_to_gate", "coupling",
             "collective thrust times the alignment of the body z-axis with the way to the gate (attitude, thrust)",
             0.5, (0.02, 5.0), {"gain": FloatParam(1.0, 0.1, 3.0)}),
]
#: The term library by form name.
TERM_LIBRARY: dict[str, TermForm] = {f.name: f for f in _LIBRARY}
#: Family → its forms.
FAMILIES: dict[str, list[str]] = {}
for _f in _LIBRARY:
    FAMILIES.setdefault(_f.family, []).append(_f.name)


class TermSpec(BaseModel):
    """One term of a program: a form of the library, its weight and parameters (missing ones: defaults)."""

    model_config = ConfigDict(extra="forbid")

    form: str = Field(description="A form of racelab.search.reward_code.TERM_LIBRARY.")
    weight: float = Field(description="Multiplies the term's value; 0 is not allowed (drop the term instead).")
    params: dict[str, bool | float] = Field(default_factory=dict, description="Parameters of the form.")

    @model_validator(mode="after")
    def _known(self) -> TermSpec:
        form = TERM_LIBRARY.get(self.form)
        if form is None:
            raise ValueError(f"unknown form {self.form!r}; forms: {', '.join(TERM_LIBRARY)}")
        if not math.isfinite(self.weight) or self.weight == 0.0:
            raise ValueError(f"{self.form}: the weight must be finite and non-zero")
        unknown = set(self.params) - set(form.defaults())
        if unknown:
            raise ValueError(f"{self.form}: unknown parameters {sorted(unknown)}; it has {sorted(form.defaults())}")
        # Numbers as the module writes them (6 significant digits): the spec and the code agree exactly.
        self.weight = float(_num(self.weight))
        params = {**form.defaults(), **self.params}
        for k in form.floats:
            params[k] = float(_num(params[k]))
        for k in form.switches:
            params[k] = bool(params[k])
        self.params = params
        return self


class ProgramSpec(BaseModel):
    """A reward program: its terms, at most one per family, in the order they are written."""

    model_config = ConfigDict(extra="forbid")

    terms: list[TermSpec] = Field(min_length=1)

    @model_validator(mode="after")
    def _one_per_family(self) -> ProgramSpec:
        seen: dict[str, str] = {}
        for t in self.terms:
            fam = TERM_LIBRARY[t.form].family
            if fam in seen:
                raise ValueError(f"{t.form} and {seen[fam]} are forms of one family ({fam}); keep one")
            seen[fam] = t.form
        return self

    def key(self) -> str:
        """Canonical JSON (terms sorted, numbers rounded): equal keys are the same program."""
        def rounded(v):
            return round(v, 6) if isinstance(v, float) else v

        terms = sorted(({"form": t.form, "weight": rounded(t.weight),
                         "params": {k: rounded(v) for k, v in sorted(t.params.items())}}
                        for t in self.terms), key=lambda t: t["form"])
        return json.dumps(terms, sort_keys=True)

    def summary(self) -> str:
        """One line: weight·form per term."""
        return ", ".join(f"{_num(t.weight)}·{t.form}" for t in self.terms)


def _num(v: float) -> str:
    """A float as a short Python literal that stays a float."""
    text = format(float(v), ".6g")
    return text if any(c in text for c in ".en") else text + ".0"


_ENV = jinja2.Environment(
    loader=jinja2.FileSystemLoader(TEMPLATES),
    undefined=jinja2.StrictUndefined,
    autoescape=False,  # Python source, not HTML
    keep_trailing_newline=True,
)
_ENV.filters["py"] = _num


def render_program(spec: ProgramSpec, *, origin: str | None = None) -> str:
    """The Python reward module of `spec` (`origin`: a line on how it was made, written as a comment)."""
    terms = [{"name": t.form, "form": t.form, "doc": TERM_LIBRARY[t.form].doc, "weight": t.weight, "p": t.params}
             for t in spec.terms]
    spec_json = json.dumps(spec.model_dump()["terms"], separators=(",", ":"))
    return _ENV.get_template("reward_module.py.j2").render(terms=terms, spec_json=spec_json, origin=origin)


# ---------------------------------------------------------------------------------------------- the gate
def check_program(source: str, *, train_envs: int = DEFAULT_TRAIN_ENVS) -> list[str]:
    """Static check here, then the numeric check in the shared check process (racelab.search.reward_sandbox:
    finite and the same term names on edge-state batches at 256 and at `train_envs` environments, within
    the time-per-call limit, under wall-clock and memory limits); returns the term names or raises
    `RewardCodeError` with the reason.
    """
    return default_sandbox().check(source, train_envs=train_envs)


# ---------------------------------------------------------------------------------------------- mutation
def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


def _new_term(form: TermForm, rng: random.Random) -> TermSpec:
    lo, hi = form.weight_range
    factor = math.exp(rng.uniform(-math.log(2), math.log(2)))
    return TermSpec(form=form.name, weight=_clip(form.weight * factor, lo, hi))


def _missing_families(spec: ProgramSpec) -> list[str]:
    present = {TERM_LIBRARY[t.form].family for t in spec.terms}
    return [f for f in FAMILIES if f not in present]


def mutate(spec: ProgramSpec, rng: random.Random) -> tuple[ProgramSpec, str]:
    """One mutation of `spec` (see the module docstring), and what it did in words."""
    terms = [t.model_copy(deep=True) for t in spec.terms]
    ops = ["rescale", "rescale", "param", "form", "add", "replace", "drop"]  # weights most often, as Eureka's
    for _ in range(20):
        op = rng.choice(ops)
        i = rng.randrange(len(terms))
        t, form = terms[i], TERM_LIBRARY[terms[i].form]
        missing = _missing_families(ProgramSpec(terms=terms))
        if op == "rescale":
            w = _clip(t.weight * math.exp(rng.uniform(-math.log(2.5), math.log(2.5))), *form.weight_range)
            if w == t.weight:
                continue
            terms[i] = t.model_copy(update={"weight": w})
            what = f"rescale {t.form} {_num(t.weight)} → {_num(w)}"
        elif op == "param":
            if not t.params:
                continue
            name = rng.choice(sorted(t.params))
            if name in form.switches:
                value: float | bool = not t.params[name]
            else:
                p = form.floats[name]
                value = _clip(t.params[name] * math.exp(rng.gauss(0.0, 0.35)), p.low, p.high)
                if p.default == 0.0 or t.params[name] == 0.0:  # a multiplicative step never leaves 0
                    value = rng.uniform(p.low, p.high)
            terms[i] = TermSpec(form=t.form, weight=t.weight, params={**t.params, name: value})
            what = f"{t.form}.{name} {t.params[name]} → {value if isinstance(value, bool) else _num(value)}"
        elif op == "form":
            others = [f for f in FAMILIES[form.family] if f != t.form]
            if not others:
                continue
            new = TERM_LIBRARY[rng.choice(others)]
            terms[i] = TermSpec(form=new.name, weight=_clip(t.weight, *new.weight_range))
            what = f"form {t.form} → {new.name}"
        elif op in ("add", "replace"):
            if not missing:
                continue
            new = TERM_LIBRARY[rng.choice(FAMILIES[rng.choice(missing)])]
            if op == "add":
                terms.append(_new_term(new, rng))
                what = f"add {new.name}"
            else:
                terms[i] = _new_term(new, rng)
                what = f"replace {t.form} by {new.name}"
        else:  # drop
            if len(terms) < 2:
                continue
            del terms[i]
            what = f"drop {t.form}"
        return ProgramSpec(terms=terms), what
    raise RuntimeError("no mutation applies")  # unreachable with the library's ranges: rescale always can


def recombine(a: ProgramSpec, b: ProgramSpec, rng: random.Random) -> tuple[ProgramSpec, str]:
    """Uniform crossover per family: each family present in either parent comes from one of them (a
    family only one parent has is kept or left out with equal odds). Never empty.
    """
    by_family = [{TERM_LIBRARY[t.form].family: t for t in p.terms} for p in (a, b)]
    terms = []
    for fam in FAMILIES:
        options = [d.get(fam) for d in by_family]
        pick = rng.choice(options)
        if pick is not None:
            terms.append(pick.model_copy(deep=True))
    if not terms:
        terms = [a.terms[0].model_copy(deep=True)]
    return ProgramSpec(terms=terms), "recombine"


def make_candidate(parents: list[ProgramSpec], rng: random.Random, *, tried: set[str],
                   recombine_p: float = 0.25) -> tuple[ProgramSpec, str]:
    """A new program from the best programs so far (`parents[0]` the best): a recombination of the two best
    with probability `recombine_p` (when there are two), else a mutation of the best; programs in `tried`
    (their `key()`) are drawn again, a few times, so that a round does not train one program twice.
    """
    for _ in range(30):
        if len(parents) >= 2 and rng.random() < recombine_p:
            spec, what = recombine(parents[0], parents[1], rng)
            spec, more = mutate(spec, rng) if spec.key() in tried else (spec, "")
            what = f"recombine + {more}" if more else what
        else:
            spec, what = mutate(parents[0], rng)
        if spec.key() not in tried:
            return spec, what
    return spec, what


def code_rng(seed: int, round_: int, sample: int) -> random.Random:
    """The RNG of one candidate: the same (seed, round, sample) always draws the same program."""
    return random.Random(f"reward_code:{seed}:{round_}:{sample}")


__all__ = ["FAMILIES", "TERM_LIBRARY", "ProgramSpec", "RewardCodeError", "TermForm", "TermSpec", "check_program",
           "code_rng", "make_candidate", "mutate", "probe_states", "recombine", "render_program"]
