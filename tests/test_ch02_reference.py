"""The chapter 2 reference reproduces the lecture and the demo behaves as the lecture says."""
import numpy as np
import pytest

from labkit import demos


def test_lecture_worked_example(reference):
    assert reference["lecture_naive"] == pytest.approx(8.55)
    assert reference["lecture_honest"] == pytest.approx(4.75)
    assert reference["lecture_gap"] == pytest.approx(3.8)
    assert reference["lecture_next_naive"] == pytest.approx(10.45)


def test_naive_fqi_grows_while_in_data_stays_bounded(reference):
    naive, in_data, bound = reference["naive_curve"], reference["in_data_curve"], reference["value_bound"]
    assert np.all(np.diff(naive[3:]) > 0), naive
    assert naive[-1] > 100 * bound, f"naive FQI should run far past {bound}: {naive[-1]}"
    assert in_data.max() <= 1.0 + 1e-9, "in-data targets cannot exceed the goal reward here"
    assert np.ptp(in_data[-5:]) < 1e-3, "in-data FQI should settle"
    finals = reference["finals"]
    assert (finals[:, 0] > bound).mean() >= 0.9 and (finals[:, 1] <= bound).all()


def test_the_naive_greedy_policy_leaves_the_data(reference):
    """The lecture's step 3 ("the greedy policy chooses it even more"), measured by cell
    fqi_greedy: the share of backups whose greedy next action is unlogged rises and stays high,
    and the OOD pick's lead grows by orders of magnitude."""
    share, lead = reference["ood_share"], reference["ood_lead"]
    assert share.shape == lead.shape == reference["naive_curve"].shape
    assert share[0] < share[2:].min() and share[2:].min() >= 0.8 and share[-1] > share[0], share
    assert np.all(lead[7:] > lead[5:-2]) and lead[-1] > 1000 * lead[0], lead


def test_worked_example_is_the_lectures_for_any_next_state(reference):
    """TODO 3's worked_example tells the lecture's story on another next state too."""
    naive, honest, gap, later = reference["worked_example"](np.array([1.0, 6.0, 2.0, 3.0]),
                                                            np.array([True, False, False, True]), 0.9, 8.0)
    assert (naive, honest, gap, later) == pytest.approx((0.9 * 6, 0.9 * 3, 0.9 * (6 - 3), 0.9 * 8))


def test_max_bias_grows_with_actions_and_noise(reference):
    table = reference["bias_table"]            # rows: number of actions, cols: noise
    assert np.all(np.diff(table[1:], axis=0) > 0), "bias should grow with the number of actions"
    assert np.all(np.diff(table[1:], axis=1) > 0), "bias should grow with the noise"
    assert abs(table[0]).max() < 0.1, "one action: no bias"


def test_backup_demo_runs_away_then_clamps():
    box = demos.ood_backup_demo()
    first_png = box.children[1].value
    for _ in range(3):
        box.controls["naive"].click()
    q = box.state["q"]
    assert q[1] == 5.0 and q[0] > 11 and "OOD action a0" in box.status.value
    assert box.children[1].value != first_png, "the figure should redraw on click"
    for _ in range(12):
        box.controls["conservative"].click()
    q = box.state["q"]
    assert q[1] == 5.0 and q[0] < 5 and q[2] < 5
    assert 0.95 * q.max() == pytest.approx(4.75) and "in-data action a1" in box.status.value
    box.controls["reset"].click()
    assert list(box.state["q"]) == [9.0, 5.0, 7.0] and box.status.value.startswith("Ready.")


def test_backup_demo_first_naive_step_matches_the_lecture():
    q, target = demos.ood_backup_step(demos.OOD_START, "naive")
    assert target == pytest.approx(8.55) and q[0] == pytest.approx(11.0)
    assert demos.ood_backup_step(q, "naive")[1] == pytest.approx(10.45)
