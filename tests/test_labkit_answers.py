"""Nothing shipped to students (labkit, the labs' given cells) computes what a TODO must.

The check (autograder/answers.py) runs each reference with recording TODO functions and calls
every labkit callable and given function on the recorded hidden-check inputs, in every
argument order. Here: it finds nothing on the repo, and it finds a copy planted in labkit,
also a differently spelled one.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from autograder import answers

PLANTED = '''
import numpy as np


def frequencies_per_state(obs, act, S, A):
    """ch01's behavioural_cloning, written with loops (not one line of the reference)."""
    table = [[0.0] * A for _ in range(S)]
    for s, a in zip(obs, act):
        table[int(s)][int(a)] += 1
    out = np.empty((S, A))
    for s in range(S):
        total = sum(table[s])
        out[s] = [x / total for x in table[s]] if total else [1.0 / A] * A
    return out


def walk(max_steps, policy, env, start):
    """ch01's rollout with its arguments in another order."""
    state, _ = env.reset(options={"start": int(start)})
    path, total = [state], 0.0
    for _ in range(max_steps):
        state, reward, done, cut, _ = env.step(int(policy[state]))
        path.append(state)
        total += reward
        if done or cut:
            break
    return np.array(path), total
'''


def test_nothing_shipped_answers_a_todo():
    start = time.perf_counter()
    findings, notes = answers.run()
    seconds = time.perf_counter() - start
    assert not findings, "\n".join(f.message() for f in findings)
    assert not [n for n in notes if "could not run" in n], notes
    assert not [n for n in notes if "not checked" in n], notes      # every TODO had telling cases
    print(f"answers check: {seconds:.1f} s ({answers.SECONDS})")


def test_a_planted_copy_of_a_todo_is_found(tmp_path):
    plant = tmp_path / "planted.py"
    plant.write_text(PLANTED)
    findings, _ = answers.run(["ch01_stitching"], planted=[plant])
    found = {(f.candidate, f.lab, f.todo): f for f in findings}
    bc = found.get(("labkit.planted.frequencies_per_state", "ch01_stitching", "behavioural_cloning"))
    assert bc is not None, [f.message() for f in findings]
    assert "labkit.planted.frequencies_per_state" in bc.message() and "q1_behavioural_cloning" in bc.message()
    assert "move it out of the student bundle" in bc.message()
    walk = found.get(("labkit.planted.walk", "ch01_stitching", "rollout"))
    assert walk is not None and walk.order == (3, 1, 0, 2), [f.message() for f in findings]


def test_results_compare_by_value_and_parts():
    assert answers.same(np.array([1, 2]), [1, 2]) and answers.same((np.ones(2), 1.0), (np.ones(2), 1.0 + 1e-12))
    assert not answers.same(np.ones(2), np.ones(3)) and not answers.same(None, 0.0)
    assert set(answers.parts((1, 2))) == {"", "[0]", "[1]"}
    assert answers.orders(3, 1, 3)[:2] == [(0, 1, 2), (0, 2, 1)] and len(answers.orders(3, 1, 3)) == 6 + 6
    assert len(answers.orders(9, 0, 9)) == answers.MAX_ORDERS


def test_hidden_regions_are_not_given_code():
    cell = "x = 1\n### BEGIN HIDDEN TESTS\ndef _ref(a):\n    return a\n### END HIDDEN TESTS\ndef given(b):\n    return b\n"
    assert answers.defined_functions(answers.released(cell)) == ["given"]


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_a_wrong_order_is_tried(order):
    todo = answers.Todo("lab", "f", "q1", [answers.Case((np.arange(3.0) + k, 2.0 + k), np.arange(3.0) + 2 * k + 2, True)
                                          for k in range(3)])
    add = (lambda a, b: a + b) if order == (0, 1) else (lambda b, a: a + b)
    assert answers.answers(add, todo, answers.telling_parts(todo.cases)) is not None


def test_given_code_that_takes_the_students_function_is_tried_with_a_blank_one():
    """A callable with a required keyword (``runaway_demo(env, log, *, fit)``) is called with a
    TODO that raises: if it answers without it, it is found; if it needs it, it is not."""
    todo = answers.Todo("lab", "f", "q1", [answers.Case((np.arange(3.0) + k, 2.0 + k), np.arange(3.0) + 2 * k + 2, True)
                                          for k in range(3)])
    keys = answers.telling_parts(todo.cases)

    def answers_alone(a, b, *, fit):
        return a + b

    def needs_the_students(a, b, *, fit):
        return fit(a, b)
    assert answers.answers(answers_alone, todo, keys) is not None
    assert answers.answers(needs_the_students, todo, keys) is None
