"""The reward-code search end to end on the CPU with a tiny budget: rounds, reflection in the run store, the
best program carried forward, resumption, and an external proposer (a local script) with its failures.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from racelab.config import ConfigError, load_config
from racelab.runs import RunStore
from racelab.search.code_search import (
    CodePreset,
    CodeSearch,
    call_proposer,
    load_candidates,
    load_code_study,
    ranked,
    run_code_search,
)
from racelab.search.study import Evaluation

# Long enough (96 steps of 4 envs) that untrained drones fall and episodes end: reflection has terms.
TINY = {"env.num_envs": 4, "ppo.num_steps_per_env": 24, "ppo.num_mini_batches": 1, "train.iterations": 4,
        "train.save_interval": 1}
PROPOSER = Path(__file__).with_name("proposer.py")


def tiny_study(**changes):
    spec, _ = load_code_study("reward_code")
    spec.presets["tiny"] = CodePreset(evaluation=Evaluation(num_envs=2), overrides=TINY)
    return spec.model_copy(update=changes)


def search(store, tmp_path, **kwargs):
    return run_code_search(tiny_study(**kwargs.pop("study", {})), store=store, preset="tiny",
                           workspace=tmp_path / "ws", output=tmp_path / "best.yaml", poll_s=0.2, **kwargs)


@pytest.mark.slow
def test_two_rounds_of_two_reflect_carry_the_best_forward_and_resume(tmp_path, capsys):
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    # A search that died right after queueing round 1, its worker holding the first run.
    crashed = CodeSearch(tiny_study(), store=store, preset="tiny", rounds=2, samples=2, workspace=tmp_path / "ws")
    crashed.queue_round(1, {})
    assert store.claim_next(crashed.driver.worker.name) is not None
    first = load_candidates(store, "reward_code")
    assert sorted(first) == [(1, 0), (1, 1)]
    out = search(store, tmp_path, rounds=2, samples=2, slots=2)
    cands = load_candidates(store, "reward_code")
    assert sorted(cands) == [(1, 0), (1, 1), (2, 0), (2, 1)]
    assert {k: c.run.id for k, c in first.items()} == {k: cands[k].run.id for k in first}  # round 1 not redone
    assert [c.run.trial for _, c in sorted(cands.items())] == [0, 1, 2, 3]
    assert cands[(1, 0)].run.origin["how"] == "initial"
    assert cands[(1, 1)].run.origin["parents"] == [cands[(1, 0)].run.id]
    for c in cands.values():
        assert c.run.status == "succeeded", c.run.error
        program_terms = {t.form for t in c.spec.terms}
        reflection = c.run.results["reflection"]
        assert set(reflection["terms"]) == program_terms | {"death"}
        assert reflection["iterations"] == 4 and len(reflection["terms"]["death"]["mean"]) == 4
        assert c.run.results["objective"] == pytest.approx(c.objective)
        assert (Path(c.run.run_dir) / "reward.py").read_text() == c.code == c.run.config["env"]["reward"]["code"]
    best_of_round_1 = ranked([cands[(1, 0)], cands[(1, 1)]])[0]
    for k in (0, 1):
        assert best_of_round_1.run.id in cands[(2, k)].run.origin["parents"]
        assert cands[(2, k)].run.origin["how"].split(" of run ")[-1].startswith(str(best_of_round_1.run.id))
    best = ranked(list(cands.values()))[0]
    assert out["best"]["run_id"] == best.run.id
    cfg = load_config(tmp_path / "best.yaml")  # the base experiment's budget with the best program
    assert cfg.env.reward.code == best.code and cfg.train.iterations == 1500
    assert (tmp_path / "best.py").read_text() == best.code
    # Rerunning the finished search trains nothing again.
    finished = {c.run.id: c.run.finished_at for c in cands.values()}
    capsys.readouterr()
    search(store, tmp_path, rounds=2, samples=2, slots=2)
    again = load_candidates(store, "reward_code")
    assert {c.run.id: c.run.finished_at for c in again.values()} == finished
    printed = capsys.readouterr().out
    assert printed.count("round  2 cand  1") == 2 and "best configuration written" in printed  # line + table


@pytest.mark.slow
def test_an_external_proposer_its_rejections_and_failures(tmp_path):
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    log = tmp_path / "proposals"
    search(store, tmp_path, rounds=2, samples=3, proposer=f"{sys.executable} {PROPOSER} {log}",
           proposer_timeout_s=3.0)
    c = load_candidates(store, "reward_code")
    assert c[(1, 0)].run.status == "succeeded" and c[(1, 1)].run.status == "succeeded"
    assert '"progress": 22.5 *' in c[(1, 1)].code  # the proposer's 15 × 1.5, fence stripped, trained as a run
    assert c[(1, 1)].run.origin["source"] == "proposer" and c[(1, 1)].run.origin["parents"] == [c[(1, 0)].run.id]
    rejected = c[(1, 2)].run
    assert rejected.status == "failed" and "line 1: imports are not allowed" in rejected.error
    assert "import os" in rejected.origin["code"] and not rejected.config["env"]["reward"]["code"]
    assert "exited with code 3" in c[(2, 0)].run.error and "model quota exceeded" in c[(2, 0)].run.error
    assert "no code (empty stdout)" in c[(2, 1)].run.error
    assert "timed out after 3 s" in c[(2, 2)].run.error
    # Round 2's proposer saw round 1's best with its reflection, and all of round 1.
    seen = json.loads((log / "r2-c0.json").read_text())
    best = ranked([c[(1, 0)], c[(1, 1)]])[0]
    assert seen["best"]["run_id"] == best.run.id and seen["best"]["code"] == best.code
    assert set(seen["best"]["reflection"]["terms"]) == {"progress", "gate", "time", "death"}
    assert "gates/episode per tenth" in seen["best"]["reflection_text"]
    assert [p["sample"] for p in seen["previous_round"]] == [0, 1, 2]
    assert "imports are not allowed" in seen["previous_round"][2]["error"]
    assert "s.progress_delta" not in seen["state_fields"] and "progress_delta" in seen["state_fields"]
    first = json.loads((log / "r1-c1.json").read_text())
    assert first["best"]["objective"] is None and "def reward_terms(s):" in first["best"]["code"]


@pytest.mark.slow
def test_proposer_output_without_a_fence_and_a_missing_command(tmp_path):
    assert call_proposer(f"{sys.executable} -c \"print('def reward_terms(s):')\"", {}, timeout_s=30) \
        == "def reward_terms(s):\n"
    with pytest.raises(RuntimeError, match="could not start"):
        call_proposer("/nonexistent/proposer", {}, timeout_s=5)


def test_code_study_file_errors_name_the_key(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("name: bad\nkind: reward_code\ninitial: {terms: [{form: warp_drive, weight: 1.0}]}\n")
    with pytest.raises(ConfigError, match="bad.yaml: initial.terms.0: Value error, unknown form 'warp_drive'"):
        load_code_study(str(f))
    with pytest.raises(ConfigError, match="not a reward_code study"):
        load_code_study("reward_weights")


def test_rounds_as_populations_resume_after_an_interruption(tmp_path, monkeypatch, capsys):
    """--population 3: each round's three candidates train as one population (one group, each its own run,
    reflected on as a lone run), and a round stopped by Ctrl-C goes on from its members' checkpoints."""
    import racelab.search.code_search as code_search

    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    perform = code_search.perform_population_here
    lines: list[str] = []

    def interrupted_once(store_, folder, log):
        def stop_after_two(line):
            lines.append(line)
            if len(lines) == 2:
                raise KeyboardInterrupt
        return perform(store_, folder, log=stop_after_two if not lines else log)

    monkeypatch.setattr(code_search, "perform_population_here", interrupted_once)
    with pytest.raises(KeyboardInterrupt):
        search(store, tmp_path, rounds=2, samples=3, population=3)
    stopped = load_candidates(store, "reward_code")
    assert sorted(stopped) == [(1, 0), (1, 1), (1, 2)]
    assert all(c.run.status == "cancelled" and c.run.error.startswith("interrupted") for c in stopped.values())
    assert all((Path(c.run.run_dir) / "model_1.pt").is_file() for c in stopped.values())
    # The folder's record is written again from the store where it is missing (a kill before it was written).
    folder = Path(stopped[(1, 0)].run.origin["population_folder"])
    (folder / "population.json").unlink()
    capsys.readouterr()
    # Run again one run at a time, the stopped round still goes on as the population it is (no worker claims it).
    search(store, tmp_path, rounds=1, samples=3, population=0)
    assert all(c.run.status == "succeeded" for c in load_candidates(store, "reward_code").values())
    out = search(store, tmp_path, rounds=2, samples=3, population=3)
    cands = load_candidates(store, "reward_code")
    assert sorted(cands) == [(r, k) for r in (1, 2) for k in range(3)]
    assert {k: c.run.id for k, c in stopped.items()} == {k: cands[k].run.id for k in stopped}  # not made again
    for r in (1, 2):
        group = {cands[(r, k)].run.group_id for k in range(3)}
        assert group == {cands[(r, 0)].run.id}  # one population per round
    for c in cands.values():
        assert c.run.status == "succeeded", c.run.error
        assert (Path(c.run.run_dir) / "reward.py").read_text() == c.code
        assert c.run.results["reflection"]["iterations"] == 4
    resumed = capsys.readouterr().out
    assert "population reward_code-r1-" in resumed and "population reward_code-r2-" in resumed
    # The resumed round went on from its checkpoints, not from the start.
    assert "resuming" in resumed and "from model_" in resumed
    for c in cands.values():
        metrics = (Path(c.run.run_dir) / "metrics.csv").read_text().splitlines()
        assert [row.split(",")[0] for row in metrics[1:]] == ["0", "1", "2", "3"]
    assert out["best"]["run_id"] == ranked(list(cands.values()))[0].run.id


def test_populations_by_default_only_for_a_full_preset_on_cuda(tmp_path):
    from racelab.config import resolve
    from racelab.search.study import default_population

    cuda, cuda1, cpu = (resolve({"train.device": d}) for d in ("cuda", "cuda:1", "cpu"))
    assert default_population("full", cuda, 5) == 5 and default_population("full", cuda1, 40) == 16
    assert default_population("quick", cuda, 5) == 0 and default_population("full", cpu, 5) == 0
    recipe = resolve({"train.stages": [{"name": "a", "iterations": 2}, {"name": "b", "iterations": 1}]}, cuda)
    assert default_population("full", recipe, 5) == 0  # a population trains one stage
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    assert CodeSearch(tiny_study(), store=store, preset="tiny", workspace=tmp_path).population == 0
    with pytest.raises(ConfigError, match="a population trains here, in one process"):
        CodeSearch(tiny_study(), store=store, preset="tiny", population=3, slots=2)
