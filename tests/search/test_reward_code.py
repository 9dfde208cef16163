"""Templated reward programs: every form renders to a checked, finite module; the seed's reward as a spec
equals the built-in terms; hand-worked values of the new forms; mutation and recombination stay valid
and are reproducible.
"""

from __future__ import annotations

import json
import math
import random

import pytest
import torch
from pydantic import ValidationError

from racelab.search.reward_code import (
    FAMILIES,
    TERM_LIBRARY,
    ProgramSpec,
    TermSpec,
    check_program,
    code_rng,
    make_candidate,
    mutate,
    probe_states,
    recombine,
    render_program,
)
from racelab.tasks.racing_env import reward_gate, reward_progress, reward_time
from racelab.tasks.reward_check import RewardCodeError, check_reward_code
from racelab.tasks.reward_program import evaluate_program, load_reward_program

SEED_SPEC = ProgramSpec(terms=[TermSpec(form="progress", weight=15.0), TermSpec(form="gate", weight=55.0),
                               TermSpec(form="time", weight=-0.08)])


def terms_of(spec: ProgramSpec, s) -> dict[str, torch.Tensor]:
    return evaluate_program(load_reward_program(render_program(spec)), s)


@pytest.mark.parametrize("form", sorted(TERM_LIBRARY))
def test_each_template_renders_a_checked_finite_module(form):
    f = TERM_LIBRARY[form]
    source = render_program(ProgramSpec(terms=[TermSpec(form=form, weight=f.weight)]), origin="test")
    check_reward_code(source)
    assert check_program(source) == [form]
    assert f"# {form}: {f.doc}" in source  # readable: each block says what it rewards
    assert "Made by: test" in source


def test_all_forms_of_different_families_render_together():
    spec = ProgramSpec(terms=[TermSpec(form=forms[-1], weight=TERM_LIBRARY[forms[-1]].weight)
                              for forms in FAMILIES.values()])
    assert check_program(render_program(spec)) == [t.form for t in spec.terms]


def test_the_seed_reward_as_a_spec_equals_the_builtin_terms():
    s = probe_states(64, seed=3)
    terms = terms_of(SEED_SPEC, s)
    torch.testing.assert_close(terms["progress"], 15.0 * reward_progress(s, clip_tight_pair=True))
    torch.testing.assert_close(terms["gate"], 55.0 * reward_gate(s))
    torch.testing.assert_close(terms["time"], -0.08 * reward_time(s))


def test_new_forms_against_hand_worked_values():
    s = probe_states(8)
    n = torch.tensor([[1.0, 0.0, 0.0]]).expand(8, 3).clone()
    s.gate_normal, s.lin_vel = n, -3.0 * n  # flying straight through the gate (along −n) at 3 m/s
    s.speed = s.lin_vel.norm(dim=1)
    s.quat = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(8, 4).clone()  # level: body z = world z
    s.actions = torch.ones(8, 4)  # full thrust
    s.pos = torch.zeros(8, 3)
    s.gate_pos = torch.tensor([[0.0, 0.0, 2.0]]).expand(8, 3).clone()  # the gate straight above
    s.ang_vel = torch.tensor([[3.0, 4.0, 0.0]]).expand(8, 3).clone()
    spec = ProgramSpec(terms=[TermSpec(form="gate_alignment", weight=1.0, params={"speed_scale": 2.0}),
                              TermSpec(form="thrust_to_gate", weight=1.0), TermSpec(form="body_rate", weight=-1.0),
                              TermSpec(form="speed_to_gate", weight=1.0)])
    t = terms_of(spec, s)
    torch.testing.assert_close(t["gate_alignment"], torch.full((8,), math.tanh(1.5)), atol=1e-5, rtol=0)
    torch.testing.assert_close(t["thrust_to_gate"], torch.ones(8), atol=1e-5, rtol=0)
    torch.testing.assert_close(t["body_rate"], torch.full((8,), -1.0))  # (‖ω‖ = 5 / ω0 = 5)²
    torch.testing.assert_close(t["speed_to_gate"], torch.zeros(8))  # no velocity toward the gate above


@pytest.mark.slow
def test_the_numeric_check_catches_a_division_by_hovering_speed():
    source = 'def reward_terms(s):\n    return {"inv": 1.0 / s.speed}\n'
    check_reward_code(source)  # statically fine
    with pytest.raises(RewardCodeError, match="'inv' is not finite"):
        check_program(source)


def test_spec_validation_names_the_problem():
    with pytest.raises(ValidationError, match="unknown form 'warp_drive'"):
        TermSpec(form="warp_drive", weight=1.0)
    with pytest.raises(ValidationError, match="unknown parameters"):
        TermSpec(form="gate", weight=1.0, params={"gain": 2.0})
    with pytest.raises(ValidationError, match="non-zero"):
        TermSpec(form="gate", weight=0.0)
    with pytest.raises(ValidationError, match="one family"):
        ProgramSpec(terms=[TermSpec(form="gate", weight=1.0), TermSpec(form="gate_fast", weight=1.0)])
    assert TermSpec(form="progress", weight=1.0).params == {"clip": 1.0, "clip_tight_pair": True}


@pytest.mark.slow
def test_mutations_are_valid_reproducible_and_varied():
    ops, spec = set(), SEED_SPEC
    for k in range(150):
        child, what = mutate(spec, random.Random(k))
        assert (child, what) == mutate(spec, random.Random(k))
        assert child.key() != spec.key()
        for t in child.terms:
            lo, hi = TERM_LIBRARY[t.form].weight_range
            assert lo <= t.weight <= hi
        ops.add(what.split()[0])
        header = next(line for line in render_program(child).splitlines() if line.startswith("# Spec: "))
        assert ProgramSpec(terms=json.loads(header[len("# Spec: "):])) == child  # the module says its spec
        spec = child if k % 10 == 0 else spec  # walk a little away from the seed
    assert {"rescale", "add", "drop", "replace", "form"} <= ops
    assert any("." in op for op in ops)  # parameter changes ("progress.clip …")
    check_program(render_program(spec))


def test_recombination_takes_each_family_from_a_parent():
    a = SEED_SPEC
    b = ProgramSpec(terms=[TermSpec(form="progress_tanh", weight=20.0), TermSpec(form="gate_alignment", weight=1.0)])
    for k in range(30):
        child, _ = recombine(a, b, random.Random(k))
        for t in child.terms:
            assert t in a.terms or t in b.terms
    tried = {a.key()}
    child, what = make_candidate([a, b], code_rng(0, 2, 1), tried=tried)
    assert child.key() not in tried and (child, what) == make_candidate([a, b], code_rng(0, 2, 1), tried=tried)
