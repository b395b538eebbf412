"""Every lab's claims hold in every term: as the lecture term draws them, and in other terms
after `build --term` redraws what breaks them (autograder/claims.py)."""
import json
import subprocess

import numpy as np
import pytest

from autograder import claims
from labkit import bandit
from labkit.term import current, parse_term, term_int, with_redraws
from conftest import REPO, load_reference

LECTURE = parse_term("lecture")


def test_every_claim_holds_in_the_lecture_term_as_drawn():
    assert claims.choose_redraws(LECTURE) == (LECTURE, {})
    assert claims.failing(LECTURE) == []


def test_the_claims_see_the_world_the_lab_draws():
    """claims.py re-draws chapter 0's world with code of its own: it must be the lab's."""
    ref = load_reference("ch00_runaway_bandit")
    assert claims._ch00_seed(LECTURE) == ref["LOG_SEED"]
    env, log = claims._ch00_lab_log(ref["LOG_SEED"])
    assert np.array_equal(log["actions"], ref["log"]["actions"])
    naive, cons, q = claims._ch00_policies(env, log)
    assert (naive, cons) == (ref["naive_index"], ref["cons_index"])
    np.testing.assert_allclose(q, ref["q_hat"], rtol=1e-9, atol=1e-12)


def test_the_chapter2_4_6_claims_see_the_worlds_the_labs_draw():
    """claims.py solves chapters 2, 4 and 6 again with code of its own: on the lecture term
    its numbers must be the reference notebooks' (the visible checks the claims stand for)."""
    term = current()
    ref = load_reference("ch02_ood_overestimation")
    naive, in_data = claims._ch02_runs(claims._ch02_seed(term))[0]
    np.testing.assert_allclose(naive, ref["naive_curve"], rtol=1e-8)
    np.testing.assert_allclose(in_data, ref["in_data_curve"], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(claims._ch02_runs(claims._ch02_seed(term))[:, 0, -1], ref["finals"][:, 0], rtol=1e-8)
    ref = load_reference("ch04_policy_constraints")
    world = claims.ch04_world(term)
    np.testing.assert_allclose(world["q_hat"], ref["q_hat"], rtol=1e-12)
    np.testing.assert_allclose(world["true"], ref["leash_true"], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(world["ood"], ref["leash_ood"], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(world["bcq_true"], ref["bcq_true"], rtol=1e-12)
    assert list(claims.CH04_BCQ) == list(ref["BCQ_THRESHOLDS"]) and np.array_equal(claims.CH04_EPSILONS, ref["EPSILONS"])
    ref = load_reference("ch06_iql")
    for mine, theirs in zip(claims.ch06_property_samples(term), ref["property_samples"].values()):
        np.testing.assert_array_equal(mine, theirs)
    curves = [claims.ch06_expectiles(x, ref["PROPERTY_TAUS"]) for x in ref["property_samples"].values()]
    np.testing.assert_allclose(curves, ref["property_curves"], rtol=1e-9, atol=1e-12)


@pytest.fixture(scope="module")
def swept():
    return claims.sweep(20)


def test_on_twenty_terms_every_claim_holds_after_the_builds_redraws(swept):
    for claim, raw, fixed in swept:
        print(f"{claim.lab} {raw:2d} -> {fixed:2d} / 20  {claim.text}")
        assert fixed == 20, f"{claim.lab}: '{claim.text}' fails in {20 - fixed} of 20 terms even after redraws"


def test_the_redraw_is_needed_and_deterministic():
    """Some term's first draw breaks a chapter 0 claim (so the check can fail); its redraw
    is the same every time, holds every claim and is what the lab then reads."""
    broken = next(name for name in claims.sample_terms(50) if claims.failing(parse_term(name)))
    term, redraws = claims.choose_redraws(parse_term(broken))
    assert redraws and claims.choose_redraws(parse_term(broken)) == (term, redraws)
    assert claims.failing(term) == []
    assert term_int("ch00-log", 0, 0, 10_000, term) != term_int("ch00-log", 0, 0, 10_000, parse_term(broken))


def test_set_term_records_the_redraws_and_the_labs_read_them(tmp_path, monkeypatch):
    from autograder.terms import set_term
    broken = next(name for name in claims.sample_terms(50) if claims.failing(parse_term(name)))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    data = tmp_path / "data"
    lines = []
    from labkit import datasets   # this test is about term.json, not training
    monkeypatch.setattr(datasets, "TRAINED", {})
    monkeypatch.setattr(datasets, "ARTEFACTS", dict(datasets.GENERATORS))
    set_term(broken, data, log=lines.append)
    saved = json.loads((data / "term.json").read_text())
    assert saved["term"] == broken and saved["redraws"] == claims.choose_redraws(parse_term(broken))[1]
    assert any("redrawn" in line for line in lines), lines
    assert current(data) == claims.choose_redraws(parse_term(broken))[0]
    # a damaged redraw count is refused with the command that rebuilds it
    (data / "term.json").write_text(json.dumps({"term": broken, "redraws": {"ch00-log": "two"}}))
    with pytest.raises(ValueError, match="build --term"):
        current(data)


def test_the_chapter0_demo_picks_inside_the_data_in_every_sampled_term():
    for name in claims.sample_terms(20):
        term = claims.choose_redraws(parse_term(name))[0]
        env, log = claims._ch00_lab_log(claims._ch00_seed(term))
        models = bandit.demo_models(env, log, fit=claims.ridge_fit)
        i = int(np.argmax(models["conservative"][-1]))
        logged = env.actions[log["actions"]]
        assert logged.min() <= env.actions[i] <= logged.max(), f"{name}: the conservative pick left the data"
        top = bandit.demo_ylim(models)[1]
        assert max(float(m.max()) for m in models["naive"]) <= top, f"{name}: the naive marker is off the axes"


def test_a_claim_that_no_redraw_can_satisfy_is_named():
    impossible = claims.Claim("ch00_runaway_bandit", "never true", ("ch00-log",), lambda term: False)
    with pytest.raises(RuntimeError, match="never true"):
        claims.choose_redraws(parse_term("2027-spring"), [impossible])


def test_the_terms_check_command_as_the_readme_prints_it():
    command = ".venv/bin/python -m autograder terms check --n 50"
    assert command in (REPO / "README.md").read_text()
    run = subprocess.run(command, shell=True, cwd=REPO, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "every claim holds in every term after redraws" in run.stdout
    assert all(f"/ 50  {c.text}" in run.stdout for c in claims.CLAIMS), run.stdout
